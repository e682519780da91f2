import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from cast_jax.sim import geometry

coord = st.floats(-10, 10)


@settings(max_examples=50, deadline=None)
@given(coord, coord, st.floats(-np.pi, np.pi), coord, coord)
def test_frames_round_trip(x, y, yaw, px, py):
    pose = np.array([x, y, yaw])
    point = np.array([[px, py]])
    back = geometry.to_world_frame(geometry.to_robot_frame(point, pose), pose)
    np.testing.assert_allclose(back, point, atol=1e-9)


def test_robot_frame_axes():
    pose = np.array([1.0, 1.0, np.pi / 2])  # facing +y
    np.testing.assert_allclose(geometry.to_robot_frame([[1.0, 2.0]], pose), [[1.0, 0.0]], atol=1e-12)
    np.testing.assert_allclose(geometry.to_robot_frame([[0.0, 1.0]], pose), [[0.0, 1.0]], atol=1e-12)


def test_wrap_angle():
    np.testing.assert_allclose(geometry.wrap_angle([3 * np.pi / 2, -3 * np.pi / 2, 0.1]),
                               [-np.pi / 2, np.pi / 2, 0.1])


@settings(max_examples=50, deadline=None)
@given(coord, coord)
def test_segment_distance_matches_dense_sampling(px, py):
    seg = np.array([[0.0, 0.0, 3.0, 1.0]])
    samples = np.linspace(0, 1, 20001)[:, None] * [3.0, 1.0]
    brute = np.min(np.linalg.norm(samples - [px, py], axis=1))
    assert abs(geometry.distance_to_segments(np.array([[px, py]]), seg)[0, 0] - brute) < 1e-3


def test_box_distance():
    box = np.array([[0.0, 0.0, np.pi / 2, 1.0, 0.5]])  # long axis along y
    pts = np.array([[0.0, 0.0], [1.5, 0.0], [0.0, 2.0], [1.5, 2.0]])
    np.testing.assert_allclose(geometry.distance_to_boxes(pts, box)[:, 0],
                               [0.0, 1.0, 1.0, np.hypot(1.0, 1.0)])


def test_ray_hits():
    dirs = np.array([[1.0, 0.0], [0.0, 1.0]])
    dist, u = geometry.ray_segment_hits(np.zeros(2), dirs, np.array([[2.0, -1.0, 2.0, 1.0]]))
    assert dist[0, 0] == 2.0 and u[0, 0] == 0.5 and np.isinf(dist[1, 0])
    circ = geometry.ray_circle_hits(np.zeros(2), dirs, np.array([[3.0, 0.0, 0.5]]))
    assert circ[0, 0] == 2.5 and np.isinf(circ[1, 0])


def test_resample_polyline_spacing():
    pts = geometry.resample_polyline(np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0]]), 0.2)
    steps = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    assert len(pts) == 11
    np.testing.assert_allclose(steps[steps > 0.15], 0.2, atol=0.06)
