import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cast_jax.models import paligemma as pg
from tests.models.conftest import init, random_inputs, tiny_config


def _count(config):
    return pg.count_params(jax.eval_shape(lambda: pg.init_params(config, jax.random.key(0))))


def test_3b_224_parameter_count_is_exact():
    assert _count(pg.get_config("3b-224")) == 2_923_335_408


@pytest.mark.parametrize(("n", "rows"), [(128, 257_408), (512, 257_792)])
def test_action_tokens_add_padded_rows(n, rows):
    config = pg.get_config("3b-224", num_action_tokens=n)
    assert config.vocab_size == rows and rows % 128 == 0
    assert _count(config) == 2_923_335_408 + (rows - 257_152) * 2048


def test_448_variant_only_grows_the_position_embedding():
    assert _count(pg.get_config("3b-448")) - _count(pg.get_config("3b-224")) == (1024 - 256) * 1152


def test_big_vision_key_layout():
    shapes = jax.eval_shape(lambda: pg.init_params(pg.get_config("3b-224"), jax.random.key(0)))
    llm, img = shapes["llm"], shapes["img"]
    assert llm["embedder"]["input_embedding"].shape == (257_152, 2048)
    assert llm["layers"]["attn"]["q_einsum"]["w"].shape == (18, 8, 2048, 256)
    assert llm["layers"]["attn"]["kv_einsum"]["w"].shape == (18, 2, 1, 2048, 256)
    assert llm["layers"]["attn"]["attn_vec_einsum"]["w"].shape == (18, 8, 256, 2048)
    assert llm["layers"]["mlp"]["gating_einsum"].shape == (18, 2, 2048, 16_384)
    assert llm["layers"]["mlp"]["linear"].shape == (18, 16_384, 2048)
    assert llm["final_norm"]["scale"].shape == (2048,)
    assert img["embedding"]["kernel"].shape == (14, 14, 3, 1152)
    assert img["pos_embedding"].shape == (1, 256, 1152)
    block = img["Transformer"]["encoderblock"]
    assert block["MultiHeadDotProductAttention_0"]["query"]["kernel"].shape == (27, 1152, 16, 72)
    assert block["MultiHeadDotProductAttention_0"]["out"]["kernel"].shape == (27, 16, 72, 1152)
    assert block["MlpBlock_0"]["Dense_0"]["kernel"].shape == (27, 1152, 4304)
    assert img["head"]["kernel"].shape == (1152, 2048)


def test_equal_heads_use_fused_qkv():
    shapes = jax.eval_shape(lambda: init(tiny_config(num_heads=2, num_kv_heads=2, head_dim=24)))
    assert shapes["llm"]["layers"]["attn"]["qkv_einsum"]["w"].shape == (2, 3, 2, 48, 24)


def test_padding_does_not_change_real_logits(layout):
    config = tiny_config(**layout)
    params, model = init(config), pg.PaliGemma(config)
    image, tokens, input_mask, mask_ar = random_inputs(3, 8)
    base = model.apply({"params": params}, image, tokens, input_mask, mask_ar)
    # Pad at the end, and insert padding in the middle of the first example: real-token logits are unchanged.
    pad = lambda x, v: jnp.concatenate([x[:, :2], jnp.full((x.shape[0], 3), v, x.dtype), x[:, 2:]], axis=1)
    moved = model.apply({"params": params}, image, pad(tokens, 0), pad(input_mask, False), pad(mask_ar, False))
    moved = jnp.concatenate([moved[:, :2], moved[:, 5:]], axis=1)
    real = np.asarray(input_mask)
    np.testing.assert_allclose(np.asarray(moved)[real], np.asarray(base)[real], atol=1e-5)


def test_prefix_lm_information_flow():
    config = tiny_config()
    params, model = init(config), pg.PaliGemma(config)
    image, tokens, input_mask, mask_ar = random_inputs(1, 8)  # prefix 0..5, suffix 6..7
    apply = lambda t: np.asarray(model.apply({"params": params}, image, t, input_mask, mask_ar))[0]
    base = apply(tokens)
    later_suffix = apply(tokens.at[0, 7].set(5))
    np.testing.assert_allclose(later_suffix[:7], base[:7], atol=1e-6)  # nothing sees a later suffix token
    later_prefix = apply(tokens.at[0, 5].set(5))
    assert np.abs(later_prefix[0] - base[0]).max() > 1e-4  # the prefix is bidirectional


def test_logits_positions_gather_the_same_rows():
    config = tiny_config()
    params, model = init(config), pg.PaliGemma(config)
    image, tokens, input_mask, mask_ar = random_inputs(2, 8)
    full = model.apply({"params": params}, image, tokens, input_mask, mask_ar)
    positions = jnp.array([[1, 4, 6], [0, 2, 3]])
    some = model.apply({"params": params}, image, tokens, input_mask, mask_ar, positions)
    np.testing.assert_allclose(some, jnp.take_along_axis(full, positions[..., None], axis=1), atol=1e-5)


def test_remat_policies_give_the_same_gradients():
    image, tokens, input_mask, mask_ar = random_inputs(2, 8)

    def grads(policy):
        config = tiny_config(remat_policy=policy)
        model = pg.PaliGemma(config)
        loss = lambda p: jnp.mean(model.apply({"params": p}, image, tokens, input_mask, mask_ar) ** 2)
        return jax.grad(loss)(init(tiny_config()))

    ref = grads("none")
    for policy in ("nothing_saveable", "dots_saveable"):
        jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, atol=1e-6, rtol=1e-5), ref, grads(policy))


def test_bfloat16_compute_tracks_float32():
    """bf16 compute (f32 params, f32 logits/softmax) stays within 3% of the f32 logit scale on a tiny model."""
    image, tokens, input_mask, mask_ar = random_inputs(2, 8)
    params = init(tiny_config())
    out = {}
    for dtype in ("float32", "bfloat16"):
        model = pg.PaliGemma(tiny_config(dtype=dtype))
        out[dtype] = np.asarray(model.apply({"params": params}, image, tokens, input_mask, mask_ar), np.float32)
    real = np.asarray(input_mask)
    scale = np.abs(out["float32"][real]).max()
    assert np.abs(out["bfloat16"][real] - out["float32"][real]).max() <= 0.03 * scale
    bf16_params = jax.tree.map(lambda x: x.astype(jnp.bfloat16), params)
    model = pg.PaliGemma(tiny_config(dtype="bfloat16", param_dtype="bfloat16"))
    assert jnp.isfinite(model.apply({"params": bf16_params}, image, tokens, input_mask, mask_ar)).all()


def test_config_round_trips_and_rejects_bad_values():
    config = tiny_config()
    assert pg.PaliGemmaConfig.from_dict(config.to_dict()) == config
    with pytest.raises(ValueError, match="unknown PaliGemma variant"):
        pg.get_config("3b-999")
    with pytest.raises(ValueError, match="num_kv_heads"):
        tiny_config(num_heads=4, num_kv_heads=3)
    with pytest.raises(ValueError, match="unknown dtype"):
        dataclasses.replace(config, dtype="float8")
    with pytest.raises(ValueError, match="remat_policy"):
        dataclasses.replace(config, remat_policy="sometimes")


def test_wrong_image_size_is_a_clear_error():
    config = tiny_config()
    params, model = init(config), pg.PaliGemma(config)
    _, tokens, input_mask, mask_ar = random_inputs(1, 4)
    with pytest.raises(ValueError, match=r"expected images \[B, 28, 28, 3\]"):
        model.apply({"params": params}, jnp.zeros((1, 32, 32, 3), jnp.uint8), tokens, input_mask, mask_ar)
