"""The atomic task's data: per-frame labels (short turns included) and the input pipeline's balanced,
windowed, resumable stream of them."""

from __future__ import annotations

import numpy as np
import pytest
import tensorflow as tf
from hypothesis import given, settings

from cast_jax.atomic_commands import ATOMIC_COMMANDS
from cast_jax.augment.decompose import chunk_band, decompose, frame_labels
from cast_jax.data.trajectory import atomic_frames, navigation_targets
from cast_jax.errors import ConfigError

from .conftest import SPACING, behaviour_episodes, tiny_model_config
from .test_decompose import trajectories, unicycle

HORIZON = 8


def targets_of(positions, yaws, spacing=SPACING):
    t, _ = navigation_targets(tf.constant(positions, tf.float32), tf.constant(yaws, tf.float32), spacing, HORIZON)
    return t.numpy()


def test_short_turn_segments_give_samples():
    # 12 straight steps, a sharp left turn (3 steps of 0.5 rad), 14 straight steps.
    rates = np.concatenate([np.zeros(12), np.full(3, 0.5), np.zeros(14)])
    positions, yaws = unicycle(rates, np.full(len(rates), 0.2))
    turns = [s for s in decompose(positions, yaws, waypoint_spacing=0.2) if s.command == "turn left"]
    assert turns and all(s.steps < HORIZON for s in turns)  # no chunk fits inside (the authors' rule: none)
    labels = frame_labels(positions, yaws, targets_of(positions, yaws), waypoint_spacing=0.2)
    left = np.flatnonzero(labels == ATOMIC_COMMANDS.index("turn left"))
    assert len(left) >= 2 and all(any(t in s.frames for s in turns) for t in left)


@settings(max_examples=40, deadline=None)
@given(trajectories(max_len=40))
def test_labels_lie_in_segments_of_their_command_and_chunks_in_its_band(traj):
    positions, yaws = traj
    targets = targets_of(positions, yaws)
    labels = frame_labels(positions, yaws, targets, waypoint_spacing=0.2)
    assert labels.shape == (len(yaws),) and labels.dtype == np.int32
    segments = decompose(positions, yaws, waypoint_spacing=0.2)
    frames = np.flatnonzero(labels >= 0)
    for t in frames:
        assert t <= len(yaws) - 1 - HORIZON  # the whole chunk is recorded
        assert [s.command for s in segments if t in s.frames] == [ATOMIC_COMMANDS[labels[t]]]
    if len(frames):
        np.testing.assert_array_equal(np.asarray(chunk_band(targets[frames])), labels[frames])
        np.testing.assert_array_equal(chunk_band(targets[frames], xp=np), labels[frames])  # numpy == jax bands


def as_recorded(positions, yaws):
    """Poses as the pipeline reads them (float32 records): labels at band edges depend on the precision."""
    return positions.astype(np.float32), yaws.astype(np.float32)


def test_tf_atomic_frames_match_the_numpy_labels():
    positions, yaws = as_recorded(*behaviour_episodes()["train"][0][1:])
    targets = targets_of(positions, yaws)
    labels = frame_labels(positions, yaws, targets, waypoint_spacing=SPACING)
    for i, command in enumerate(ATOMIC_COMMANDS):
        got = atomic_frames(tf.constant(positions, tf.float32), tf.constant(yaws, tf.float32), tf.constant(SPACING),
                            tf.constant(targets), command)
        np.testing.assert_array_equal(got.numpy(), labels == i)


# --- through the input pipeline ------------------------------------------------------------------------


def task_config(data_dir, tmp_path, **data):
    from configs.atomic import get_config

    config = get_config("tiny")
    small = tiny_model_config().to_dict()
    config.model.update({k: tuple(v) if isinstance(v, list) else v for k, v in small.items() if k in config.model})
    config.data.source, config.data.name, config.data.data_dir = "rlds", "behaviours", data_dir
    config.data.shuffle_buffer, config.data.num_threads = 200, 1
    config.data.update(data)
    config.batch_size, config.eval.batch_size = 24, 12
    config.cache_dir, config.workdir = str(tmp_path / "cache"), str(tmp_path / "run")
    return config


def expected_samples(split: str) -> dict[tuple[str, int], tuple[int, np.ndarray]]:
    """{(episode id, frame): (command index, raw chunk [H, 2])} computed directly from the poses."""
    out = {}
    for name, positions, yaws in behaviour_episodes()[split]:
        positions, yaws = as_recorded(positions, yaws)
        targets = targets_of(positions, yaws)
        labels = frame_labels(positions, yaws, targets, waypoint_spacing=SPACING)
        for t in np.flatnonzero(labels >= 0):
            out[(name, int(t))] = (int(labels[t]), targets[t])
    return out


@pytest.fixture(scope="module")
def task(behaviour_data, tmp_path_factory):
    from cast_jax.tasks.atomic import AtomicTask

    return AtomicTask(task_config(behaviour_data, tmp_path_factory.mktemp("atomic_task")))


def test_pipeline_batches_hold_each_frame_with_its_command_window_and_chunk(task):
    from cast_jax.tasks.atomic import AtomicBatch

    expected = expected_samples("train")
    center, scale = task.normalization().center, task.normalization().scale
    pipeline = task.pipeline("train", 24, seed=0, metadata=True)
    for _, raw in zip(range(4), pipeline, strict=False):
        batch = AtomicBatch.from_pipeline(raw, task.model_config)
        assert batch.image.shape == (24, 2, 32, 32, 3) and batch.image_mask.shape == (24, 2)
        for i, (episode, frame) in enumerate(zip(raw["episode_id"], raw["frame_index"], strict=True)):
            command, chunk = expected[(episode.decode(), int(frame))]
            assert batch.command_index[i] == command == batch.command[i]  # embedding ids = command indices
            np.testing.assert_allclose(batch.actions[i] * scale + center, chunk, atol=1e-5)
            # The window is frames t-1, t of the same episode; before the episode start it is masked.
            assert abs(int(batch.image[i, 1, 0, 0, 0]) - 3 * frame) <= 2
            assert batch.image_mask[i, 0] == (frame > 0)
            if frame > 0:
                assert abs(int(batch.image[i, 0, 0, 0, 0]) - 3 * (frame - 1)) <= 2


def test_action_bounds_are_the_training_samples_min_and_max(task):
    chunks = np.stack([c for _, c in expected_samples("train").values()]).reshape(-1, 2)
    norm = task.normalization()
    np.testing.assert_allclose(norm.center - norm.scale, chunks.min(0), atol=1e-5)
    np.testing.assert_allclose(norm.center + norm.scale, chunks.max(0), atol=1e-5)


def test_train_stream_is_label_balanced_and_resumes(task):
    counts = np.bincount([c for c, _ in expected_samples("train").values()], minlength=6)
    assert counts.max() >= 3 * counts.min() > 0  # the data itself is far from balanced
    stream = task.train_stream(0, 1)
    batches = [b for _, b in zip(range(30), stream, strict=False)]
    shares = np.bincount(np.concatenate([b.command_index for b in batches]), minlength=6) / (30 * 24)
    assert np.all(np.abs(shares - 1 / 6) < 0.06), shares  # 720 draws: 4 standard deviations
    state = stream.get_state()
    after = [b for _, b in zip(range(2), stream, strict=False)]
    resumed = task.train_stream(0, 1)
    resumed.set_state(state)
    for a, b in zip(after, resumed, strict=False):
        np.testing.assert_array_equal(a.command_index, b.command_index)
        np.testing.assert_array_equal(a.image, b.image)


def test_eval_stream_is_a_fixed_round_robin_over_the_commands(task):
    first = [b for _, b in zip(range(2), task.eval_stream(0, 1), strict=False)]
    again = [b for _, b in zip(range(2), task.eval_stream(0, 1), strict=False)]
    for a, b in zip(first, again, strict=True):
        np.testing.assert_array_equal(a.image, b.image)
    np.testing.assert_array_equal(first[0].command_index, np.tile(np.arange(6), 2))


def test_bad_data_is_named(task, behaviour_data, tmp_path):
    from cast_jax.tasks.atomic import AtomicTask

    with pytest.raises(ConfigError, match="nowhere"):
        AtomicTask(task_config(behaviour_data, tmp_path, name="nowhere")).normalization()
    with pytest.raises(ConfigError, match=r"data\.name"):
        AtomicTask(task_config(behaviour_data, tmp_path, name="")).normalization()
    # A dataset without a single turn sample cannot train a balanced policy: the error names the source.
    from cast_jax.data import schema

    moving = np.arange(40) * SPACING
    episode = schema.hindsight_episode("straight", "sim_office", [schema.encode_image(np.zeros((32, 32, 3), np.uint8))]
                                       * 40, np.stack([moving, 0 * moving], -1), 0 * moving, (), SPACING)
    schema.write_episodes(tmp_path / "straight", "straight", {"train": [episode], "val": [episode]})
    with pytest.raises(ConfigError, match=r"straight/turn left.*no training frames"):
        AtomicTask(task_config(str(tmp_path / "straight"), tmp_path, name="straight")).normalization()


def test_a_host_without_samples_of_a_command_fails_instead_of_waiting_forever(tmp_path):
    from cast_jax.data import schema
    from cast_jax.data.rlds import BadEpisodeError
    from cast_jax.tasks.atomic import AtomicTask

    blank = schema.encode_image(np.zeros((32, 32, 3), np.uint8))
    turning = [schema.hindsight_episode(name, "sim_office", [blank] * len(yaws), positions, yaws, (), SPACING)
               for name, positions, yaws in behaviour_episodes()["train"][:4]]
    line = np.arange(40) * SPACING
    straight = [schema.hindsight_episode(f"straight{k}", "sim_office", [blank] * 40, np.stack([line, 0 * line], -1),
                                         0 * line, (), SPACING) for k in range(4)]
    # Host 0 reads the first four records (every command), host 1 the straight ones (only "go forward").
    schema.write_episodes(tmp_path / "tfds", "split_hosts", {"train": turning + straight, "val": turning})
    task = AtomicTask(task_config(str(tmp_path / "tfds"), tmp_path, name="split_hosts"))
    next(iter(task.train_stream(0, 2)))
    with pytest.raises(BadEpisodeError, match=r"split_hosts/turn left.*host 1 of 2 has no training frame"):
        next(iter(task.train_stream(1, 2)))
