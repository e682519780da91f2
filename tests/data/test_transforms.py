"""Unit tests of the pure transforms: targets, frame masks, instruction sampling, windows, statistics, batches."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import tensorflow as tf
from data_helpers import hand_targets
from hypothesis import given, settings
from hypothesis import strategies as st

from cast_jax.data import statistics, trajectory
from cast_jax.data.batches import PromptEncoder, TokenizerSpec, make_model_inputs, with_prompts_of
from cast_jax.data.config import Normalization, TrajectoryConfig
from cast_jax.tokenizers import BinActionTokenizer, VocabLayout

FAST = settings(max_examples=25, deadline=None)


@FAST
@given(n=st.integers(2, 20), horizon=st.integers(1, 9), seed=st.integers(0, 2**16), spacing=st.floats(0.05, 1.0))
def test_navigation_targets_match_hand_computation(n, horizon, seed, spacing):
    rng = np.random.default_rng(seed)
    positions = rng.normal(0, 3, (n, 2))
    yaws = rng.uniform(-np.pi, np.pi, n)
    targets, mask = trajectory.navigation_targets(tf.constant(positions, tf.float32), tf.constant(yaws, tf.float32),
                                                  tf.constant(spacing), horizon)
    for t in range(n):
        want, want_mask = hand_targets(positions.astype(np.float32), yaws.astype(np.float32), t, horizon, spacing)
        np.testing.assert_array_equal(mask[t], want_mask)
        np.testing.assert_allclose(targets[t], want, atol=1e-4 / spacing)


def test_navigation_targets_frame_convention():
    """Driving forward along +y while facing +y is (+1, 0); a step to the robot's left is (0, +1)."""
    positions = tf.constant([[0.0, 0.0], [0.0, 0.2], [-0.2, 0.2]])
    yaws = tf.constant([np.pi / 2, np.pi / 2, np.pi / 2])
    targets, mask = trajectory.navigation_targets(positions, yaws, tf.constant(0.2), 2)
    np.testing.assert_allclose(targets[0], [[1, 0], [0, 1]], atol=1e-6)
    np.testing.assert_array_equal(mask, [[True, True], [True, False], [False, False]])


@FAST
@given(n=st.integers(1, 15), horizon=st.integers(1, 6))
def test_per_step_targets(n, horizon):
    action = np.arange(n * 3, dtype=np.float32).reshape(n, 3)
    targets, mask = trajectory.per_step_targets(tf.constant(action), horizon)
    for t in range(n):
        for k in range(horizon):
            assert bool(mask[t, k]) == (t + k < n)
            np.testing.assert_array_equal(targets[t, k], action[t + k] if t + k < n else 0)


@FAST
@given(b=st.integers(0, 10), future=st.integers(1, 10), label_frames=st.one_of(st.none(), st.integers(0, 12)))
def test_counterfactual_rule(b, future, label_frames):
    n = b + 1 + future
    observed = tf.constant(np.arange(n) <= b)
    _, mask = trajectory.per_step_targets(tf.zeros([n, 2]), 4)
    cfg = TrajectoryConfig(horizon=4, counterfactual_label_frames=label_frames)
    got = np.flatnonzero(trajectory.train_frame_mask(observed, mask, tf.constant(b), cfg).numpy())
    first = 0 if label_frames is None else max(0, b - label_frames)
    np.testing.assert_array_equal(got, np.arange(first, b + 1))  # b itself always trains, nothing after it


def test_frames_without_targets_never_train():
    _, mask = trajectory.per_step_targets(tf.zeros([5, 2]), 3)
    m = trajectory.train_frame_mask(tf.ones([5], tf.bool), mask, tf.constant(-1), TrajectoryConfig(horizon=3))
    np.testing.assert_array_equal(m, [True] * 5)  # per-step: the last action is real
    full = TrajectoryConfig(horizon=3, require_full_chunk=True)
    np.testing.assert_array_equal(trajectory.train_frame_mask(tf.ones([5], tf.bool), mask, tf.constant(-1), full),
                                  [True, True, True, False, False])


@settings(max_examples=15, deadline=None)
@given(k=st.integers(1, 5), empties=st.lists(st.integers(0, 5), max_size=3), seed=st.integers(0, 1000))
def test_instruction_sampling_is_uniform_over_non_empty(k, empties, seed):
    labels = [f"label {i}" for i in range(k)]
    for pos in empties:
        labels.insert(min(pos, len(labels)), "" if pos % 2 else "  ")
    n = 4000
    chosen, ok = trajectory.sample_instructions(tf.constant(labels), tf.constant(n), tf.constant([seed, 7], tf.int64))
    assert bool(ok)
    counts = {s: int(np.sum(chosen.numpy() == s.encode())) for s in set(labels)}
    assert all(counts[s] == 0 for s in labels if not s.strip())
    for s in labels:
        if s.strip():  # each candidate within 5 sigma of n / k (first and last included: no off-by-one)
            assert abs(counts[s] - n / k) < 5 * np.sqrt(n * (1 / k) * (1 - 1 / k)) + 1
    again, _ = trajectory.sample_instructions(tf.constant(labels), tf.constant(n), tf.constant([seed, 7], tf.int64))
    np.testing.assert_array_equal(chosen, again)  # seeded


def test_instruction_sampling_without_candidates():
    chosen, ok = trajectory.sample_instructions(tf.constant(["", " "]), tf.constant(3), tf.constant([0, 0], tf.int64))
    assert not bool(ok) and list(chosen.numpy()) == [b""] * 3


@FAST
@given(n=st.integers(1, 30), cap=st.integers(1, 10), seed=st.integers(0, 100))
def test_subsampling_keeps_at_most_cap_of_the_allowed_frames(n, cap, seed):
    rng = np.random.default_rng(seed)
    allowed = rng.random(n) < 0.7
    kept = trajectory.subsample_frames(tf.constant(allowed), cap, tf.constant([seed, 1], tf.int64)).numpy()
    assert kept.sum() == min(cap, allowed.sum()) and not (kept & ~allowed).any()


def test_observation_window():
    observed = tf.constant([True, True, True, False])
    images, mask = trajectory.observation_window(tf.constant(["a", "b", "c", ""]), observed, 3)
    np.testing.assert_array_equal(images[2], [b"a", b"b", b"c"])
    np.testing.assert_array_equal(mask[0], [False, False, True])
    np.testing.assert_array_equal(mask[3], [True, True, False])


# --- statistics ------------------------------------------------------------------------------------


def _chunks(values: np.ndarray, mask: np.ndarray, split: int):
    yield 0, values[:split], mask[:split]
    yield 1, values[split:], mask[split:]


def test_statistics_are_exact_below_the_reservoir():
    rng = np.random.default_rng(0)
    values = rng.normal([1.0, -2.0, 0.5], [0.5, 2.0, 0.0], (300, 4, 3))
    mask = rng.random((300, 4)) < 0.8
    st_ = statistics.compute_statistics(_chunks(values, mask, 120), dim=3, source_labels=["a", "b"])
    flat = values[mask]
    np.testing.assert_allclose(st_.mean, flat.mean(0), atol=1e-12)
    np.testing.assert_allclose(st_.std, flat.std(0), atol=1e-12)
    np.testing.assert_allclose(st_.p01, np.quantile(flat, 0.01, axis=0))
    np.testing.assert_allclose(st_.p99, np.quantile(flat, 0.99, axis=0))
    np.testing.assert_array_equal(st_.min, flat.min(0))
    assert st_.count == mask.sum() and st_.frames_per_source == {"a": 120, "b": 180}
    norm = st_.normalization(Normalization.BOUNDS)
    center, scale = norm.center, norm.scale
    clipped = (np.abs((flat - center) / scale) > 1).mean(0)
    np.testing.assert_allclose(st_.clip_fraction["bounds"], clipped)
    # Dimension 2 is constant: it is centred, never divided by ~0.
    assert statistics.degenerate_dims(st_, Normalization.NORMAL).tolist() == [False, False, True]
    assert scale[2] == 1.0
    np.testing.assert_allclose(norm.normalize(flat)[:, 2], 0, atol=1e-12)


def test_minmax_normalization_maps_the_extremes_onto_the_unit_box_and_clips_nothing():
    rng = np.random.default_rng(3)
    values = rng.standard_t(2, (400, 4, 2)) * [1.0, 3.0] + [0.5, 0.0]  # heavy tails: BOUNDS clips some
    st_ = statistics.compute_statistics(_chunks(values, np.ones((400, 4), bool), 100), dim=2, source_labels=["a", "b"])
    x = st_.normalization(Normalization.MINMAX).normalize(values.reshape(-1, 2))
    np.testing.assert_allclose(x.min(0), -1.0, atol=1e-6)
    np.testing.assert_allclose(x.max(0), 1.0, atol=1e-6)
    assert (st_.clip_fraction["minmax"] == 0).all() and (st_.clip_fraction["bounds"] > 0).all()
    # Statistics written before MINMAX existed still load (nothing is clipped by definition).
    old = st_.to_json()
    del old["clip_fraction"]["minmax"]
    assert (statistics.ActionStatistics.from_json(old).clip_fraction["minmax"] == 0).all()


def test_statistics_reservoir_estimates_quantiles_of_large_data():
    rng = np.random.default_rng(1)
    values = rng.uniform(0, 1, (20000, 2, 1))
    st_ = statistics.compute_statistics(_chunks(values, np.ones((20000, 2), bool), 5000), dim=1,
                                        source_labels=["a", "b"], reservoir_size=4000)
    assert abs(st_.p01[0] - 0.01) < 0.006 and abs(st_.p99[0] - 0.99) < 0.006
    np.testing.assert_allclose(st_.mean, values.mean(), atol=1e-12)  # moments stay exact


def test_unnormalized_dims_and_round_trip():
    rng = np.random.default_rng(2)
    values = rng.normal(3, 2, (50, 2, 3))
    st_ = statistics.compute_statistics(_chunks(values, np.ones((50, 2), bool), 10), dim=3, source_labels=["a", "b"])
    norm = st_.normalization(Normalization.NORMAL, unnormalized_dims=[2])
    assert norm.center[2] == 0 and norm.scale[2] == 1
    x = values.reshape(-1, 3)
    np.testing.assert_allclose(norm.unnormalize(norm.normalize(x)), x, atol=1e-5)
    back = statistics.ActionStatistics.from_json(st_.to_json())
    np.testing.assert_array_equal(back.p99, st_.p99)


def test_statistics_cache_key_follows_content_and_transform(branch_data, tmp_path):
    import shutil

    from data_helpers import cast_source, pipeline_config

    from cast_jax.data.pipeline import DataPipeline

    moved = tmp_path / "moved"
    shutil.copytree(branch_data.data_dir, moved)
    a = DataPipeline(pipeline_config([cast_source(branch_data.data_dir)], tmp_path), train=False)
    b = DataPipeline(pipeline_config([cast_source(moved)], tmp_path), train=False)
    assert a.statistics["cast_sim"].key == b.statistics["cast_sim"].key  # moving files keeps the cache
    assert len(list((tmp_path / "stats").glob("*.json"))) == 1
    c = DataPipeline(pipeline_config([cast_source(moved)], tmp_path, trajectory=TrajectoryConfig(horizon=4)),
                     train=False)
    assert c.statistics["cast_sim"].key != a.statistics["cast_sim"].key  # a new transform recomputes


# --- batches ---------------------------------------------------------------------------------------


@pytest.fixture
def encoder(spm_model_path):
    layout = VocabLayout(base_size=512, num_action_tokens=32)
    return PromptEncoder(TokenizerSpec(spm_model_path, BinActionTokenizer(32, 3, 2, layout.first_action_id),
                                       max_prefix_len=16))


def test_model_inputs_layout_and_loss_mask(encoder):
    images = np.zeros((2, 8, 8, 3), np.uint8)
    actions = np.array([[[-1, 0], [0.5, 1], [0, 0]], [[0.1, 0.2], [0.3, 0.4], [0.9, -0.9]]], np.float32)
    action_mask = np.array([[True, True, False], [True, True, True]])
    out = make_model_inputs(images, ["move along the wall", b"turn left"], actions, encoder=encoder,
                            action_mask=action_mask, dataset_id=np.array([0, 1]), branch_id=np.array([1, 0]))
    assert out.tokens.shape == (2, 16 + 7) and out.tokens.dtype == np.int32
    for i in range(2):
        prompt = encoder(["move along the wall", "turn left"][i])
        p = len(prompt) + 2
        np.testing.assert_array_equal(out.tokens[i, :p], [2, *prompt, encoder.text.newline_id])
        np.testing.assert_array_equal(out.tokens[i, p : p + 6], encoder.spec.action.encode(actions[i]))
        assert out.tokens[i, p + 6] == 1  # EOS
        np.testing.assert_array_equal(out.mask_ar[i], (np.arange(23) >= p) & (np.arange(23) < p + 7))
        want_loss = np.zeros(23, bool)
        want_loss[p : p + 6] = np.repeat(action_mask[i], 2)
        want_loss[p + 6] = True
        np.testing.assert_array_equal(out.loss_mask[i], want_loss)
        assert out.input_mask[i].sum() == p + 7
    assert out.dataset_id.dtype == np.int32 and out.branch_id.tolist() == [1, 0]


def test_serving_lays_out_only_the_prefix(encoder):
    out = make_model_inputs(np.zeros((1, 8, 8, 3), np.uint8), ["go"], None, encoder=encoder)
    assert out.tokens.shape == (1, 16) and not out.mask_ar.any() and out.actions is None
    train = make_model_inputs(np.zeros((1, 8, 8, 3), np.uint8), ["go"], np.zeros((1, 3, 2), np.float32),
                              encoder=encoder)
    np.testing.assert_array_equal(out.tokens[0], train.tokens[0, :16] * train.input_mask[0, :16]
                                  * ~train.mask_ar[0, :16])


@pytest.mark.parametrize("order", list(itertools.permutations(range(3))))
def test_prompt_swap_equals_the_batch_built_with_swapped_instructions(encoder, order):
    instructions = ["go", "move along the white wall on the right", "turn left"]  # prompts of different lengths
    actions = np.random.default_rng(0).uniform(-1, 1, (3, 3, 2)).astype(np.float32)
    action_mask = np.array([[True, True, True], [True, False, False], [True, True, True]])
    images = np.arange(3, dtype=np.uint8)[:, None, None, None].repeat(8, 1).repeat(8, 2).repeat(3, 3)
    batch = make_model_inputs(images, instructions, actions, encoder=encoder, action_mask=action_mask)
    swapped = with_prompts_of(batch, np.array(order))
    want = make_model_inputs(images, [instructions[j] for j in order], actions, encoder=encoder,
                             action_mask=action_mask)
    for field in ("tokens", "input_mask", "mask_ar", "loss_mask"):
        np.testing.assert_array_equal(np.asarray(getattr(swapped, field)), getattr(want, field), err_msg=field)
    np.testing.assert_array_equal(swapped.image, images)  # the image and the targets stay the example's own
    np.testing.assert_array_equal(swapped.actions, actions)


def test_model_inputs_reject_bad_shapes(encoder):
    with pytest.raises(ValueError, match="uint8"):
        make_model_inputs(np.zeros((1, 8, 8, 3), np.float32), ["go"], None, encoder=encoder)
    with pytest.raises(ValueError, match="actions shape"):
        make_model_inputs(np.zeros((1, 8, 8, 3), np.uint8), ["go"], np.zeros((1, 4, 2)), encoder=encoder)


# --- frames ----------------------------------------------------------------------------------------


def _gradient(h: int = 40, w: int = 48) -> tf.Tensor:
    yy, xx = np.mgrid[0:h, 0:w]
    return tf.constant(np.stack([60 + 2 * xx, 60 + 3 * yy, 120 + xx - yy], -1).astype(np.uint8))


def test_augmentation_is_seeded_and_ops_draw_independently():
    from cast_jax.data import frames
    from cast_jax.data.config import FrameConfig

    crop_only = FrameConfig(image_size=(40, 48), augment=True, brightness=0, contrast=0, saturation=0, hue=0)
    with_brightness = FrameConfig(image_size=(40, 48), augment=True, brightness=0.1, contrast=0, saturation=0, hue=0)
    seed = tf.constant([3, 4], tf.int64)
    a = frames.augment(_gradient(), seed, crop_only).numpy().astype(int)
    np.testing.assert_array_equal(a, frames.augment(_gradient(), seed, crop_only))  # seeded
    assert not np.array_equal(a, frames.augment(_gradient(), tf.constant([3, 5], tf.int64), crop_only))
    # Turning brightness on keeps the same crop: the difference is one constant shift.
    diff = frames.augment(_gradient(), seed, with_brightness).numpy().astype(int) - a
    assert diff.std() < 1.0 and abs(diff.mean()) > 0.5


def test_history_dropout_never_drops_the_current_frame():
    from cast_jax.data import frames

    masks = np.stack([frames.history_dropout(tf.ones([4], tf.bool), 0.5, tf.constant([i, 0], tf.int64)).numpy()
                      for i in range(400)])
    assert masks[:, -1].all()
    assert abs(masks[:, :-1].mean() - 0.5) < 0.06


def test_decode_resize():
    from cast_jax.data import frames, schema

    data = tf.constant(schema.encode_image(np.full((10, 20, 3), 77, np.uint8), "png"))
    out = frames.decode_resize(data, tf.constant(True), (6, 8)).numpy()
    assert out.shape == (6, 8, 3) and (out == 77).all()
    assert (frames.decode_resize(tf.constant(b""), tf.constant(False), (6, 8)).numpy() == 0).all()


# --- mixing ----------------------------------------------------------------------------------------


@settings(max_examples=5, deadline=None)
@given(weights=st.lists(st.floats(0.05, 5.0), min_size=2, max_size=4), seed=st.integers(0, 1000))
def test_mixture_matches_its_weights(weights, seed):
    from cast_jax.data import mixture

    probs = mixture.mixture_weights(weights)
    sources = [tf.data.Dataset.from_tensors(np.int64(i)).repeat() for i in range(len(weights))]
    n = 3000
    draws = np.fromiter(mixture.mix(sources, probs, seed=seed, train=True).take(n).as_numpy_iterator(), np.int64)
    for i, p in enumerate(probs):
        assert abs((draws == i).mean() - p) < 5 * np.sqrt(p * (1 - p) / n) + 1e-3


def test_evaluation_mixture_is_a_round_robin_full_pass():
    from cast_jax.data import mixture

    sources = [tf.data.Dataset.range(0, 3), tf.data.Dataset.range(10, 11), tf.data.Dataset.range(0),
               tf.data.Dataset.range(20, 24)]
    got = list(mixture.mix(sources, mixture.mixture_weights([1, 1, 1, 1]), seed=0, train=False).as_numpy_iterator())
    assert got == [0, 10, 20, 1, 21, 2, 22, 23]  # each source in turn, empty and exhausted ones skipped


def test_mixture_weights_balance_and_reject_nonsense():
    from cast_jax.data import mixture

    np.testing.assert_allclose(mixture.mixture_weights([0.4, 0.4, 0.2]), [0.4, 0.4, 0.2])
    np.testing.assert_allclose(mixture.mixture_weights([1, 1], sizes=[100, 300]), [0.25, 0.75])
    with pytest.raises(ValueError, match="positive sum"):
        mixture.mixture_weights([0, 0])
