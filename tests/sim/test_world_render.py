import numpy as np
import pytest

from cast_jax.sim.constants import WORLD_KINDS
from cast_jax.sim.layouts import generate_world
from cast_jax.sim.render import Renderer
from cast_jax.sim.world import COLOURS


@pytest.mark.parametrize("kind", WORLD_KINDS)
def test_layouts_are_valid_and_seeded(kind):
    for seed in range(25):  # each build checks overlaps and a clear start
        world = generate_world(kind, seed)
        for k in {o.kind for o in world.objects}:
            same = [o for o in world.objects if o.kind == k]
            if len(same) > 1 and k not in ("bush", "tree") and not (k == "chair" and kind == "kitchen"):
                assert len({o.colour for o in same}) == len(same), (kind, seed, k)
        for role, element in world.roles.items():
            assert element in {o.id for o in world.objects} | {s.id for s in world.structures}, role
    assert generate_world(kind, 3) == generate_world(kind, 3)
    assert generate_world(kind, 3) != generate_world(kind, 4)


def test_unknown_world_kind():
    with pytest.raises(ValueError, match="unknown world kind 'mars'"):
        generate_world("mars", 0)


def test_render_shape_and_determinism(room):
    renderer = Renderer(room, image_size=64)
    a = renderer.render(np.array([0.0, 0.0, 0.0]))
    assert a.shape == (64, 64, 3) and a.dtype == np.uint8
    np.testing.assert_array_equal(a, renderer.render(np.array([0.0, 0.0, 0.0])))
    assert not np.array_equal(a, renderer.render(np.array([0.0, 0.0, 1.0])))


def test_render_shows_object_ahead_in_its_colour(room):
    image = Renderer(room, image_size=64).render(np.array([3.0, 0.0, 0.0]))  # bin 2 m ahead
    centre = image[32, 30:34].astype(float)
    blue = np.array(COLOURS["blue"], dtype=float)
    assert np.all(np.abs(centre / np.linalg.norm(centre, axis=1, keepdims=True)
                         - blue / np.linalg.norm(blue)) < 0.1)
    # Turned away, the bin is gone from the centre column.
    away = Renderer(room, image_size=64).render(np.array([3.0, 0.0, np.pi]))
    assert not np.allclose(away[32, 30:34], image[32, 30:34], atol=30)


def test_render_left_is_left(room):
    # Facing +x from (5, 1): the chair at (5, 2) is to the left, outside the view; turn 45 deg left.
    image = Renderer(room, image_size=64).render(np.array([4.0, 1.0, np.pi / 4]))
    red = np.all(np.abs(image.astype(int) - COLOURS["red"]) < 60, axis=-1)
    cols = np.nonzero(red.any(axis=0))[0]
    assert len(cols) and cols.mean() < 32  # the chair at bearing 0 .. +45 deg shows left of centre


def test_renderer_validates_arguments(room):
    with pytest.raises(ValueError, match="image_size"):
        Renderer(room, image_size=2)
    with pytest.raises(ValueError, match="fov"):
        Renderer(room, fov=3.2)
