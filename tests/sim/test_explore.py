"""The explorer's recordings: any length allowed by its config, each ending with the robot standing."""

from __future__ import annotations

import numpy as np
import pytest

from cast_jax.sim.constants import ACTION_HORIZON
from cast_jax.sim.detectors import REACH_DISTANCE
from cast_jax.sim.explore import ExplorerConfig, explore
from cast_jax.sim.layouts import generate_world


def _standing_tail(poses: np.ndarray) -> int:
    """How many final frames repeat the last pose."""
    same = np.all(poses == poses[-1], axis=1)
    return len(poses) - int(np.flatnonzero(~same)[-1]) - 1 if not same.all() else len(poses)


@pytest.mark.parametrize("frames", [2, 5, 6, 12, 13])
def test_short_recordings_stand_for_their_second_half(room, frames):
    poses = explore(room, np.random.default_rng(frames), ExplorerConfig(min_frames=frames, max_frames=frames))
    assert poses.shape == (frames, 3)
    assert _standing_tail(poses) >= frames // 2 + 1  # the halt and the pose it repeats


def test_long_recordings_end_with_a_whole_chunk_of_standing(room):
    for seed in range(3):
        poses = explore(room, np.random.default_rng(seed), ExplorerConfig(min_frames=60, max_frames=60))
        assert poses.shape == (60, 3)
        assert _standing_tail(poses) >= ACTION_HORIZON + 3
        assert np.all(np.isfinite(poses))


def test_the_robot_stands_once_at_the_end_where_the_benchmark_counts_the_object_reached():
    """No waits mid-way (a chunk that stands and then drives on would teach standing anywhere): the robot stands
    only at the end, after approaching an object, within the detectors' reach distance of it."""
    ends = []
    for kind in ("office", "kitchen", "park"):
        for seed in range(2):
            world = generate_world(kind, seed)
            poses = explore(world, np.random.default_rng(seed), ExplorerConfig(min_frames=120, max_frames=120))
            still = np.all(np.diff(poses, axis=0) == 0, axis=1)
            starts = [i for i in range(len(still)) if still[i] and (i == 0 or not still[i - 1])]
            assert len(starts) == 1 and still[starts[0]:].all(), starts
            ends.append(min(float(o.distance(poses[-1:, :2])[0]) for o in world.objects))
    assert max(ends) <= REACH_DISTANCE, ends


def test_turns_are_arcs_not_turns_on_the_spot():
    """A chunk holds positions only, so a turn on the spot would read as standing: the robot turns on arcs,
    backing out of one where a forward arc would touch what it approached."""
    frames = on_the_spot = 0
    for kind in ("office", "kitchen", "park"):
        for seed in range(3):
            poses = explore(generate_world(kind, seed), np.random.default_rng(seed),
                            ExplorerConfig(min_frames=120, max_frames=120))
            step = np.linalg.norm(np.diff(poses[:, :2], axis=0), axis=1)
            turn = np.abs(np.angle(np.exp(1j * np.diff(poses[:, 2]))))
            frames += len(step)
            on_the_spot += int(np.sum((step < 0.02) & (turn > 0.05)))
    assert on_the_spot <= 0.01 * frames, (on_the_spot, frames)


def test_min_speed_is_a_fraction():
    with pytest.raises(ValueError, match="min_speed"):
        ExplorerConfig(min_speed=0.0)
