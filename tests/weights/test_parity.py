"""Logit parity with transformers' PaliGemmaForConditionalGeneration (torch CPU, float32, eager attention).

Padded batches with a prefix and a suffix, so the prefix-LM mask (token_type_ids) and the padding
(attention_mask) are both exercised. Tolerance: max |diff| <= 1e-4 x max |logits|.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from cast_jax.weights import open_checkpoint, save_hf, save_npz
from tests.weights.helpers import (
    TEXT_CONFIGS,
    hf_logits,
    load_hf,
    our_logits,
    padded_batch,
    random_params,
    relative_error,
    tiny_config,
)

pytestmark = pytest.mark.parity
TOLERANCE = 1e-4


def _hf_model(config, seed: int = 0):
    """A transformers PaliGemma built from explicit sizes (not from our exporter), every weight random."""
    import torch
    from transformers import PaliGemmaConfig, PaliGemmaForConditionalGeneration

    torch.set_num_threads(1)
    t, v = config.text, config.vision
    hf_config = PaliGemmaConfig(
        vision_config={"model_type": "siglip_vision_model", "hidden_size": v.width, "intermediate_size": v.mlp_dim,
                       "num_hidden_layers": v.depth, "num_attention_heads": v.num_heads,
                       "image_size": v.image_size, "patch_size": v.patch_size, "vision_use_head": False},
        text_config={"model_type": "gemma", "hidden_size": t.width, "intermediate_size": t.mlp_dim,
                     "num_hidden_layers": t.depth, "num_attention_heads": t.num_heads,
                     "num_key_value_heads": t.num_kv_heads, "head_dim": t.head_dim,
                     "vocab_size": config.vocab.num_rows, "rope_theta": t.rope_base},
        image_token_index=config.vocab.image_token_id, vocab_size=config.vocab.num_rows,
        projection_dim=t.width, hidden_size=t.width,
    )
    model = PaliGemmaForConditionalGeneration(hf_config)
    generator = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in model.parameters():
            p.copy_(0.2 * torch.randn(p.shape, generator=generator))
    return model.eval()


def _assert_close(ours, ref, batch, what):
    diff, scale = relative_error(ours, ref, batch.input_mask)
    print(f"{what}: max|diff| {diff:.3g}, logit scale {scale:.3g}, ratio {diff / scale:.3g}")
    assert diff <= TOLERANCE * scale, f"{what}: max|diff| {diff} > {TOLERANCE} x logit scale {scale}"


@pytest.mark.parametrize("name", sorted(TEXT_CONFIGS))
def test_hf_to_cast_jax(name, tmp_path):
    config = tiny_config(name)
    model = _hf_model(config)
    model.save_pretrained(tmp_path / "hf")
    checkpoint = open_checkpoint(tmp_path / "hf")
    assert checkpoint.format == "hf" and checkpoint.notes == ()
    assert checkpoint.config == config
    batch = padded_batch(config)
    _assert_close(our_logits(config, checkpoint.params(), batch), hf_logits(model, config, batch), batch,
                  f"HF -> cast_jax [{name}]")


@pytest.mark.parametrize("name", sorted(TEXT_CONFIGS))
def test_cast_jax_to_hf(name, tmp_path):
    config = tiny_config(name)
    params = random_params(config)
    save_hf(params, config, tmp_path / "hf")
    batch = padded_batch(config)
    _assert_close(hf_logits(load_hf(tmp_path / "hf"), config, batch), our_logits(config, params, batch), batch,
                  f"cast_jax -> HF [{name}]")


@pytest.mark.parametrize("name", sorted(TEXT_CONFIGS))
def test_big_vision_to_cast_jax_to_hf(name, tmp_path):
    config = tiny_config(name)
    params = random_params(config, seed=3)
    save_npz(params, config, tmp_path / "ckpt.npz")
    checkpoint = open_checkpoint(tmp_path / "ckpt.npz", config)
    loaded = checkpoint.params()
    for path, a in _flat(params).items():  # the .npz round trip is exact
        np.testing.assert_array_equal(_flat(loaded)[path], a, err_msg=path)
    save_hf(loaded, checkpoint.config, tmp_path / "hf")
    batch = padded_batch(config, seed=1)
    _assert_close(hf_logits(load_hf(tmp_path / "hf"), config, batch), our_logits(config, params, batch), batch,
                  f"big_vision -> cast_jax -> HF [{name}]")


def test_hf_round_trip_is_exact(tmp_path):
    """cast_jax -> HF -> cast_jax gives back every array bit for bit (the reshapes are exact inverses)."""
    config = tiny_config("gqa", num_action_tokens=16)
    params = random_params(config)
    from cast_jax.tokenizers.action import BinActionTokenizer

    bins = BinActionTokenizer(num_bins=16, horizon=4, action_dim=2, first_token_id=config.vocab.first_action_id)
    save_hf(params, config, tmp_path / "hf", action_tokenizer=bins)
    checkpoint = open_checkpoint(tmp_path / "hf")
    assert checkpoint.config == config and checkpoint.action_tokenizer == bins and checkpoint.notes == ()
    loaded = _flat(checkpoint.params())
    assert loaded.keys() == _flat(params).keys()
    for path, a in _flat(params).items():
        np.testing.assert_array_equal(loaded[path], a, err_msg=path)


def _flat(tree):
    from cast_jax.weights.tree import flatten

    return flatten(tree)


def test_tiny_configs_cover_the_reshape_cases():
    """The parity configs include N*H != D and K > 1 (the official converter's reshapes need neither)."""
    texts = [dataclasses.asdict(t) for t in TEXT_CONFIGS.values()]
    assert any(t["num_heads"] * t["head_dim"] != t["width"] for t in texts)
    assert any(1 < t["num_kv_heads"] < t["num_heads"] for t in texts)
    assert any(t["num_kv_heads"] == t["num_heads"] for t in texts)
