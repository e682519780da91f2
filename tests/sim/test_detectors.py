import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cast_jax.sim import detectors
from cast_jax.sim.detectors import Rollout


def line(start, end, n=30):
    return np.linspace(start, end, n)


def test_reach_within_half_metre_succeeds_beyond_fails(room):
    # The bin is a 0.25 m disc at (5, 0); end 0.4 m / 0.6 m from its outline.
    near = Rollout(line((0.0, 0.0), (5.0 - 0.25 - 0.4, 0.0)))
    far = Rollout(line((0.0, 0.0), (5.0 - 0.25 - 0.6, 0.0)))
    assert detectors.reached(room, near, "bin", allow_target_contact=True)
    assert not detectors.reached(room, far, "bin", allow_target_contact=True)


def test_reach_contact_rules(room):
    touching = Rollout(line((0.0, 0.0), (4.56, 0.0)), collided_with="bin")
    assert detectors.reached(room, touching, "bin", allow_target_contact=True)
    assert not detectors.reached(room, touching, "bin", allow_target_contact=False)
    hit_other = Rollout(line((0.0, 0.0), (4.4, 0.0)), collided_with="chair")
    assert not detectors.reached(room, hit_other, "bin", allow_target_contact=True)


@settings(max_examples=60, deadline=None)
@given(st.floats(-2.5, 2.5), st.floats(-2.5, 2.5))
def test_reach_matches_final_distance(room, x, y):
    end = np.array([5.0 + x, y])
    rollout = Rollout(np.stack([np.zeros(2), end]))
    expected = max(0.0, np.hypot(x, y) - 0.25) <= 0.5
    assert detectors.reached(room, rollout, "bin", allow_target_contact=True) == expected


def test_along_wall(room):
    # The south wall is y = -3; y = -2.3 is 0.7 m from it.
    assert detectors.along(room, Rollout(line((1.0, -2.3), (4.0, -2.3))), ("south",))
    leaves = np.concatenate([line((1.0, -2.3), (2.5, -2.3), 16), line((2.5, -1.0), (6.0, -1.0))])
    assert not detectors.along(room, Rollout(leaves), ("south",))  # 1.5 m near it, then away
    crash = Rollout(line((1.0, -2.3), (4.0, -2.3)), collided_with="wall_s")
    assert not detectors.along(room, crash, ("south",))


def test_along_needs_every_structure(room):
    path = Rollout(line((1.0, -2.3), (4.0, -2.3)))
    assert not detectors.along(room, path, ("south", "wall_n"))  # far from the north wall


def test_longest_run_is_contiguous():
    positions = np.stack([np.arange(10.0), np.zeros(10)], axis=1)
    distances = np.array([0, 0, 0, 5, 0, 0, 0, 0, 5, 0.0])
    assert detectors.longest_run_near(distances, positions, 1.0) == pytest.approx(3.0)


def test_beside_left_and_right(room):
    left = Rollout(line((0.0, 0.0), (5.0, 0.8)))
    right = Rollout(line((0.0, 0.0), (5.0, -0.8)))
    assert detectors.beside(room, left, "bin", "left")
    assert not detectors.beside(room, left, "bin", "right")
    assert detectors.beside(room, right, "bin", "right")
    assert not detectors.beside(room, Rollout(line((0.0, 0.0), (5.0, 0.2))), "bin", "left")
    assert not detectors.beside(room, Rollout(line((0.0, 0.0), (5.0, 0.8)), "chair"), "bin", "left")
    assert not detectors.beside(room, Rollout(line((0.0, 0.0), (1.0, 2.0))), "bin", "left")
    with pytest.raises(ValueError, match="side"):
        detectors.beside(room, left, "bin", "up")


def test_rollout_shape_is_checked():
    with pytest.raises(ValueError, match=r"\(T, 2\)"):
        Rollout(np.zeros((3, 3)))
