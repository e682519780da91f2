import time

import numpy as np
import pytest

from cast_jax.sim.world import COLOURS
from cast_jax.tabletop.gripper import initial_state, step
from cast_jax.tabletop.render import Camera, Renderer, camera_rays, project
from cast_jax.tabletop.scene import generate_scene


def test_frames_are_deterministic_and_follow_the_state(table):
    renderer = Renderer(table, image_size=64)
    state = initial_state(table)
    a = renderer.render(state)
    assert a.shape == (64, 64, 3) and a.dtype == np.uint8
    np.testing.assert_array_equal(a, Renderer(table, image_size=64).render(initial_state(table)))
    moved = step(table, state, [0.03, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0])
    assert not np.array_equal(a, renderer.render(moved))
    closed = step(table, state, [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    assert not np.array_equal(a, renderer.render(closed))  # the fingers show the gripper's state


def test_items_show_in_their_colour_left_is_left(table):
    image = Renderer(table, image_size=96).render(initial_state(table, np.array([0.25, 0.0, 0.28, 0, 0, 0])))

    def columns(colour):
        close = np.all(np.abs(image.astype(int) - COLOURS[colour]) < 70, axis=-1)
        return np.nonzero(close.any(axis=0))[0]

    red, green = columns("red"), columns("green")  # block at y = +0.1 (left), cup at y = -0.1 (right)
    assert len(red) and len(green) and red.mean() < 48 < green.mean()


def test_camera_rays_are_unit_and_centred():
    rays = camera_rays(Camera(), 33)
    np.testing.assert_allclose(np.linalg.norm(rays, axis=1), 1.0)
    centre = rays[16 * 33 + 16]
    forward = np.subtract(Camera().target, Camera().position)
    np.testing.assert_allclose(centre, forward / np.linalg.norm(forward), atol=1e-9)
    with pytest.raises(ValueError, match="image_size"):
        Renderer(generate_scene(0), image_size=4)


def test_render_speed():
    scene = generate_scene(0, objects=4, vessels=3)
    renderer, state = Renderer(scene, 128), initial_state(scene)
    start = time.perf_counter()
    for _ in range(20):
        renderer.render(state)
    assert 20 / (time.perf_counter() - start) > 20  # frames per second on a busy 2-core machine


def test_projection_inverts_the_rays():
    camera, size = Camera(), 17
    rays = camera_rays(camera, size).reshape(size, size, 3)
    points = np.array(camera.position) + 0.4 * np.stack([rays[3, 11], rays[9, 2]])
    np.testing.assert_allclose(project(camera, size, points), [[11, 3], [2, 9]], atol=1e-9)
