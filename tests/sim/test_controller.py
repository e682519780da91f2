import numpy as np
import pytest

from cast_jax.sim.controller import ControllerConfig, PDController, integrate_unicycle
from cast_jax.sim.policies import deltas_along


def test_straight_chunk_drives_at_nominal_speed():
    speed, turn = PDController().command(np.tile([1.0, 0.0], (8, 1)))
    assert speed == pytest.approx(0.8) and turn == 0.0


def test_turn_sign_and_limits():
    config = ControllerConfig(max_speed=0.5, max_turn_rate=0.7)
    left = np.tile([0.7, 0.7], (8, 1))
    speed, turn = PDController(config).command(left)
    assert 0 < speed <= 0.5 and turn == pytest.approx(0.7)
    _, turn = PDController(config).command(left * [1, -1])
    assert turn == pytest.approx(-0.7)


def test_zero_chunk_stops_and_behind_turns_in_place():
    assert PDController().command(np.zeros((8, 2))) == (0.0, 0.0)
    speed, turn = PDController().command(np.tile([-1.0, 0.1], (8, 1)))
    assert speed == 0.0 and turn != 0.0


def test_unicycle_arc_is_exact():
    poses = integrate_unicycle(np.zeros(3), 1.0, 1.0, np.pi, 10)  # half a unit circle
    np.testing.assert_allclose(poses[-1], [0.0, 2.0, np.pi], atol=1e-9)
    straight = integrate_unicycle(np.array([0, 0, np.pi / 2]), 0.8, 0.0, 0.25, 5)
    np.testing.assert_allclose(straight[-1], [0.0, 0.2, np.pi / 2], atol=1e-12)


def test_deltas_along_inverts_waypoints():
    pose = np.array([1.0, 2.0, 0.3])
    chunk = np.array([[1.0, 0.0], [1.0, 0.5], [0.5, 0.5]])
    points = np.cumsum(chunk * 0.2, axis=0) @ np.array(
        [[np.cos(0.3), np.sin(0.3)], [-np.sin(0.3), np.cos(0.3)]]) + pose[:2]
    np.testing.assert_allclose(deltas_along(points, pose), chunk, atol=1e-12)
