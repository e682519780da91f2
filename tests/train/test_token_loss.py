"""cast_jax.tasks.token_loss: sigma 0 is the integer-label cross-entropy; sigma > 0 spreads an action bin's target
over its neighbours as a normalized Gaussian, and leaves every other target one-hot."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import optax
from hypothesis import given, settings
from hypothesis import strategies as st

from cast_jax.tasks.token_loss import bin_targets, token_cross_entropy

V, FIRST, BINS = 40, 20, 16  # ids 20..35 are action bins; the rest text, EOS, padding


def _logits_and_targets(seed: int, shape=(3, 5)) -> tuple[jax.Array, jax.Array]:
    k1, k2 = jax.random.split(jax.random.key(seed))
    return jax.random.normal(k1, (*shape, V)) * 3, jax.random.randint(k2, shape, 0, V)


def test_sigma_zero_is_the_integer_label_cross_entropy():
    logits, targets = _logits_and_targets(0)
    expected = optax.softmax_cross_entropy_with_integer_labels(logits, targets)
    np.testing.assert_allclose(token_cross_entropy(logits, targets, FIRST, BINS, 0.0), expected, rtol=1e-6)


@settings(deadline=None, max_examples=30)
@given(st.integers(0, BINS - 1), st.floats(0.3, 6.0))
def test_bin_targets_are_a_distribution_peaked_at_the_bin_and_symmetric_inside_the_range(b: int, sigma: float):
    q = np.asarray(bin_targets(jnp.array(b), BINS, sigma))
    np.testing.assert_allclose(q.sum(), 1.0, rtol=1e-6)
    assert q.argmax() == b and (q >= 0).all() and q[b] > 0.5 / (1 + 2.5 * sigma)
    for k in range(1, min(b, BINS - 1 - b) + 1):  # symmetric where both neighbours exist
        np.testing.assert_allclose(q[b - k], q[b + k], rtol=1e-5)
        assert q[b - k] <= q[b - k + 1]


def test_spread_targets_equal_the_soft_label_cross_entropy_over_the_full_vocabulary():
    logits, targets = _logits_and_targets(1)
    sigma = 1.5
    got = token_cross_entropy(logits, targets, FIRST, BINS, sigma)
    is_bin = (targets >= FIRST) & (targets < FIRST + BINS)
    soft = jnp.zeros((*targets.shape, V)).at[..., FIRST:FIRST + BINS].set(
        bin_targets(jnp.clip(targets - FIRST, 0, BINS - 1), BINS, sigma))
    full = jnp.where(is_bin[..., None], soft, jax.nn.one_hot(targets, V))
    expected = optax.softmax_cross_entropy(logits, full)
    assert bool(is_bin.any()) and bool((~is_bin).any())  # both kinds of target in the test
    np.testing.assert_allclose(got, expected, rtol=1e-5)


def test_a_near_miss_costs_less_than_a_far_one_only_with_spread_targets():
    target = jnp.array([FIRST + 8])
    near = jnp.full((1, V), -5.0).at[0, FIRST + 9].set(5.0)  # confident one bin off
    far = jnp.full((1, V), -5.0).at[0, FIRST + 15].set(5.0)  # confident seven bins off
    plain = [float(token_cross_entropy(x, target, FIRST, BINS, 0.0)[0]) for x in (near, far)]
    spread = [float(token_cross_entropy(x, target, FIRST, BINS, 1.0)[0]) for x in (near, far)]
    np.testing.assert_allclose(plain[0], plain[1], rtol=1e-6)
    assert spread[0] < spread[1] - 1.0


def test_the_vla_loss_spreads_action_targets_when_the_config_says_so(tmp_path):
    from cast_jax.data.batches import PromptEncoder, make_model_inputs
    from cast_jax.tasks.vla import VLATask
    from cast_jax.train.config_loading import config_from_args

    def task(sigma: float) -> VLATask:
        return VLATask(config_from_args("nav:tiny", [("cache_dir", str(tmp_path)), ("workdir", str(tmp_path / "r")),
                                                      ("actions.bin_smoothing", str(sigma))]))

    plain, spread = task(0.0), task(2.0)
    params = plain.init_params(jax.random.PRNGKey(0))
    rng = np.random.default_rng(0)
    images = rng.integers(0, 256, (3, 28, 28, 3), dtype=np.uint8)
    actions = rng.uniform(-1, 1, (3, 8, 2)).astype(np.float32)
    zeros = np.zeros(3, np.int32)
    batch = make_model_inputs(images, ["turn left", "go", "stop"], actions, dataset_id=zeros, branch_id=zeros,
                              encoder=PromptEncoder(plain.tokenizer_spec()))
    logits, targets, weights = plain._suffix_logits(params, batch)
    a = plain.action_tokenizer
    for t, sigma in ((plain, 0.0), (spread, 2.0)):
        expected = (token_cross_entropy(logits, targets, a.first_token_id, a.num_bins, sigma) * weights).sum() \
            / weights.sum()
        np.testing.assert_allclose(t.loss(params, batch, jax.random.PRNGKey(0))[0], expected, rtol=1e-5)
    assert float(spread.loss(params, batch, None)[0]) != float(plain.loss(params, batch, None)[0])
