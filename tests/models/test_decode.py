import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cast_jax.models import attention, decode
from cast_jax.models import paligemma as pg
from cast_jax.tokenizers import vocab
from tests.models.conftest import HEAD_LAYOUTS, context_dependent, init, random_inputs, tiny_config


def _setup(layout):
    config = tiny_config(**layout)
    image, tokens, input_mask, _ = random_inputs(3, 7, seed=1)
    return pg.PaliGemma(config), context_dependent(init(config)), image, tokens, input_mask, jnp.zeros_like(input_mask)


@pytest.fixture(scope="module")
def setup():
    return _setup(HEAD_LAYOUTS["gqa"])


def test_cached_greedy_equals_full_recomputation(layout):
    model, params, image, tokens, input_mask, mask_ar = _setup(layout)
    cached = decode.generate(model, params, image, tokens, input_mask, mask_ar, max_new_tokens=12)
    full = decode.generate(model, params, image, tokens, input_mask, mask_ar, max_new_tokens=12, use_cache=False)
    np.testing.assert_array_equal(cached, full)
    assert len(np.unique(np.asarray(cached))) > 3  # not a degenerate constant output


def test_prefill_logits_and_cache_match_the_full_forward(layout):
    """The prefill runs its last layer at the last real token only: its logits are the full forward's there, and
    every layer's keys and values are those of a forward over the whole prompt (the cache a step reads)."""
    model, params, image, tokens, input_mask, mask_ar = _setup(layout)
    length = model.config.vision.num_patches + tokens.shape[1]
    logits, (k, v), cache_mask, _ = model.apply({"params": params}, image, tokens, input_mask, mask_ar, length + 3,
                                                method=pg.PaliGemma.prefill)
    last = input_mask.sum(axis=1) - 1
    full = model.apply({"params": params}, image, tokens, input_mask, mask_ar, last[:, None])[:, 0]
    np.testing.assert_allclose(logits, full, rtol=1e-5, atol=1e-5)

    def every_layer(mdl):  # the scanned stack over the whole prompt, writing a cache: no rows chosen anywhere
        x, full_input, full_ar = mdl._embed_sequence(image, tokens, input_mask, mask_ar)
        mask = jnp.pad(attention.make_attention_mask(full_input, full_ar), ((0, 0), (0, 0), (0, 3)))
        return mdl.llm(x, attention.positions_from_mask(full_input), mask, mdl.llm_cache(len(tokens), length + 3), 0)

    _, (k_full, v_full) = model.apply({"params": params}, method=every_layer)
    real = np.asarray(cache_mask)[None, :, :, None, None]
    np.testing.assert_allclose(np.where(real, k, 0), np.where(real, k_full, 0), rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(np.where(real, v, 0), np.where(real, v_full, 0), rtol=1e-6, atol=1e-6)


def test_cached_sampling_equals_full_recomputation(setup):
    model, params, image, tokens, input_mask, mask_ar = setup
    kw = dict(max_new_tokens=10, temperature=0.8, rng=jax.random.key(7))
    a = decode.generate(model, params, image, tokens, input_mask, mask_ar, **kw)
    b = decode.generate(model, params, image, tokens, input_mask, mask_ar, **kw, use_cache=False)
    np.testing.assert_array_equal(a, b)
    c = decode.generate(model, params, image, tokens, input_mask, mask_ar, **{**kw, "rng": jax.random.key(8)})
    assert not np.array_equal(a, c)


def test_each_prompt_decodes_as_if_alone(setup):
    model, params, image, tokens, input_mask, mask_ar = setup
    batch = decode.generate(model, params, image, tokens, input_mask, mask_ar, max_new_tokens=8)
    n = int(input_mask[2].sum())  # the shortest prompt, unpadded
    alone = decode.generate(model, params, image[2:], tokens[2:, :n], input_mask[2:, :n], mask_ar[2:, :n],
                            max_new_tokens=8)
    np.testing.assert_array_equal(batch[2:], alone)


def test_after_eos_only_padding():
    config = tiny_config()
    model, params = pg.PaliGemma(config), init(config)
    image, tokens, input_mask, _ = random_inputs(2, 5)
    out = decode.generate(model, params, image, tokens, input_mask, jnp.zeros_like(input_mask), max_new_tokens=4,
                          token_ids=jnp.asarray([vocab.EOS_ID]))
    np.testing.assert_array_equal(out, [[vocab.EOS_ID, 0, 0, 0]] * 2)


def test_restricted_tokens_decode_as_the_masked_full_vocabulary(setup):
    """`token_ids` projects only those embedding rows; the tokens chosen equal the full vocabulary's argmax with
    every other logit masked out, on the cached and the recomputing path."""
    model, params, image, tokens, input_mask, mask_ar = setup
    ids = jnp.arange(40, 40 + 24, 2, dtype=jnp.int32)
    kw = dict(max_new_tokens=6, token_ids=ids)
    cached = np.asarray(decode.generate(model, params, image, tokens, input_mask, mask_ar, **kw))
    np.testing.assert_array_equal(
        cached, decode.generate(model, params, image, tokens, input_mask, mask_ar, **kw, use_cache=False))
    assert set(np.unique(cached)) <= set(np.asarray(ids).tolist()) and len(np.unique(cached)) > 2
    # Teacher-force the decoded tokens and take the masked argmax at each step from full logits.
    n = tokens.shape[1]
    lengths = np.asarray(input_mask.sum(axis=1))
    seq = np.zeros((tokens.shape[0], n + 6), np.int32)
    seq_mask = np.zeros_like(seq, bool)
    seq_ar = np.arange(n + 6)[None] >= lengths[:, None]  # generated tokens attend causally
    for b, length in enumerate(lengths):
        seq[b, :length], seq[b, length:length + 6] = np.asarray(tokens[b, :length]), cached[b]
        seq_mask[b, :length + 6] = True
    rows = lengths[:, None] - 1 + np.arange(6)[None]
    logits = np.asarray(model.apply({"params": params}, image, seq, seq_mask, seq_ar, rows))
    masked = np.full_like(logits, -np.inf)
    masked[..., np.asarray(ids)] = logits[..., np.asarray(ids)]
    np.testing.assert_array_equal(np.argmax(masked, axis=-1), cached)


def test_sampling_without_key_is_an_error(setup):
    model, params, image, tokens, input_mask, mask_ar = setup
    with pytest.raises(ValueError, match="rng"):
        decode.generate(model, params, image, tokens, input_mask, mask_ar, max_new_tokens=2, temperature=1.0)


def test_median_rule_picks_the_bulk_not_the_narrow_peak():
    # One bin holds 30% (the argmax); 70% is spread over ten bins above it: the median lies in that spread.
    probs = np.full(16, 1e-9)
    probs[3] = 0.3
    probs[6:16] = 0.07
    logits = jnp.log(jnp.asarray(probs / probs.sum()))[None]
    pick = lambda rule: int(decode._pick(logits, jax.random.key(0), 0.0, rule)[0])
    assert pick("argmax") == 3
    assert pick("median") == 8  # cumulative 0.3, 0.37, 0.44, 0.51 at bins 3, 6, 7, 8


def test_median_equals_argmax_on_a_one_hot_distribution_and_cached_equals_full(setup):
    logits = jnp.full((2, 10), -30.0).at[0, 4].set(0.0).at[1, 9].set(0.0)
    for rule in decode.RULES:
        np.testing.assert_array_equal(decode._pick(logits, jax.random.key(0), 0.0, rule), [4, 9])
    model, params, image, tokens, input_mask, mask_ar = setup
    kw = dict(max_new_tokens=6, rule="median")
    np.testing.assert_array_equal(decode.generate(model, params, image, tokens, input_mask, mask_ar, **kw),
                                  decode.generate(model, params, image, tokens, input_mask, mask_ar, **kw,
                                                  use_cache=False))
    with pytest.raises(ValueError, match="unknown decoding rule 'mode'"):
        decode.generate(model, params, image, tokens, input_mask, mask_ar, max_new_tokens=2, rule="mode")
