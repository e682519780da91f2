"""The atomic task's data: samples from segments (short turns included), balanced resumable streams, the Task."""

from __future__ import annotations

import numpy as np
import tensorflow as tf
from hypothesis import given, settings
from hypothesis import strategies as st

from cast_jax.atomic_commands import ATOMIC_COMMANDS
from cast_jax.augment.decompose import chunk_band, decompose
from cast_jax.data.trajectory import navigation_targets
from cast_jax.tasks.atomic import AtomicData, AtomicStream, action_bounds, atomic_samples

from .test_decompose import trajectories, unicycle

HORIZON = 8


def targets_of(positions, yaws, spacing=0.2):
    t, _ = navigation_targets(tf.constant(positions, tf.float32), tf.constant(yaws, tf.float32), spacing, HORIZON)
    return t.numpy()


def test_short_turn_segments_give_samples():
    # 12 straight steps, a sharp left turn (3 steps of 0.5 rad), 14 straight steps.
    rates = np.concatenate([np.zeros(12), np.full(3, 0.5), np.zeros(14)])
    positions, yaws = unicycle(rates, np.full(len(rates), 0.2))
    turns = [s for s in decompose(positions, yaws, waypoint_spacing=0.2) if s.command == "turn left"]
    assert turns and all(s.steps < HORIZON for s in turns)  # no chunk fits inside (the authors' rule: none)
    frames, commands = atomic_samples(positions, yaws, targets_of(positions, yaws), waypoint_spacing=0.2, context=3)
    left = frames[commands == ATOMIC_COMMANDS.index("turn left")]
    assert len(left) >= 2 and all(any(t in s.frames for s in turns) for t in left)


@settings(max_examples=40, deadline=None)
@given(trajectories(max_len=40), st.integers(1, 3))
def test_samples_lie_in_segments_of_their_command_and_chunks_in_its_band(traj, context):
    positions, yaws = traj
    targets = targets_of(positions, yaws)
    frames, commands = atomic_samples(positions, yaws, targets, waypoint_spacing=0.2, context=context)
    segments = decompose(positions, yaws, waypoint_spacing=0.2)
    for t, c in zip(frames, commands, strict=True):
        assert context - 1 <= t <= len(yaws) - 1 - HORIZON
        assert [s.command for s in segments if t in s.frames] == [ATOMIC_COMMANDS[c]]
    if len(frames):
        np.testing.assert_array_equal(np.asarray(chunk_band(targets[frames])), commands)


def toy_data(counts=(5, 1, 3, 0, 7, 2), context=2):
    commands = np.concatenate([np.full(n, i) for i, n in enumerate(counts)])
    s = len(commands)
    rng = np.random.default_rng(0)
    images = np.arange(s + context, dtype=np.uint8)[:, None, None, None] * np.ones((1, 4, 4, 3), np.uint8)
    windows = np.arange(s)[:, None] + np.arange(context)[None]
    return AtomicData(images, windows, commands, rng.normal(size=(s, HORIZON, 2)).astype(np.float32))


def stream(data, tiny_config, *, train=True, seed=0, batch_size=6):
    return AtomicStream(data, batch_size=batch_size, seed=seed, process_index=0, train=train, config=tiny_config,
                        bounds=action_bounds(data.actions))


def test_train_stream_is_balanced_deterministic_and_resumes(tiny_config):
    data = toy_data()
    a = stream(data, tiny_config)
    it = iter(a)
    first = [next(it) for _ in range(3)]
    state = a.get_state()
    fourth = next(it)
    b = stream(data, tiny_config)
    b.set_state(state)
    np.testing.assert_array_equal(next(iter(b))["command_index"], fourth["command_index"])
    np.testing.assert_array_equal(next(iter(stream(data, tiny_config)))["actions"], first[0]["actions"])
    batch = first[0]
    assert batch["image"].shape == (6, 2, 4, 4, 3) and batch["actions"].shape == (6, HORIZON, 2)
    assert np.all(np.abs(batch["actions"]) <= 1.0)
    # The image window and the command belong to the same sample.
    np.testing.assert_array_equal(batch["command"], batch["command_index"])  # embedding ids = command indices
    sample = batch["image"][:, 0, 0, 0, 0].astype(int)  # frame tag = sample index
    np.testing.assert_array_equal(data.commands[sample], batch["command_index"])
    # Balanced: the five present commands come up equally often although their counts are 1..7.
    drawn = np.concatenate([b["command_index"] for _, b in zip(range(200), stream(data, tiny_config), strict=False)])
    shares = np.bincount(drawn, minlength=6) / len(drawn)
    assert shares[3] == 0 and np.all(np.abs(shares[[0, 1, 2, 4, 5]] - 0.2) < 0.03)


def test_eval_stream_is_one_fixed_balanced_pass(tiny_config):
    data = toy_data(counts=(4, 3, 5, 3, 6, 3))
    batches = list(stream(data, tiny_config, train=False))
    again = list(stream(data, tiny_config, train=False))
    assert len(batches) == 3  # 3 samples of each of 6 commands, 6 per batch
    for a, b in zip(batches, again, strict=True):
        np.testing.assert_array_equal(a["command_index"], b["command_index"])
    np.testing.assert_array_equal(np.bincount(np.concatenate([b["command_index"] for b in batches])), [3] * 6)


def test_action_bounds_map_onto_the_unit_box():
    actions = np.random.default_rng(1).normal(size=(50, HORIZON, 2)) * [1.0, 0.3] + [0.9, 0.0]
    b = action_bounds(actions)
    normalized = (actions - b["center"]) / b["scale"]
    np.testing.assert_allclose(normalized.reshape(-1, 2).min(0), -1.0, atol=1e-6)
    np.testing.assert_allclose(normalized.reshape(-1, 2).max(0), 1.0, atol=1e-6)
