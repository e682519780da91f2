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
