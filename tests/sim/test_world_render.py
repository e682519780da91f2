import numpy as np
import pytest

from cast_jax.sim import render
from cast_jax.sim.constants import WORLD_KINDS
from cast_jax.sim.explore import explore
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


def _painted(renderer: Renderer, pose: np.ndarray, surfaces: bool = False) -> np.ndarray | tuple[np.ndarray, ...]:
    """The renderer's image by the plain method it must match bit for bit: float spans painted far to near; with
    `surfaces`, also the id of what each pixel shows, painted the same way."""
    from cast_jax.sim import geometry

    n, kind, world = renderer.size, renderer.world.kind, renderer.world
    segs = [(*w.start, *w.end) for w in world.walls]
    seg_style = [(*render.MATERIALS[w.material][0], 0.0, w.height, render.MATERIALS[w.material][1])
                 for w in world.walls]
    seg_owner, circle_owner = list(range(len(world.walls))), []
    for i, o in enumerate(world.objects, start=len(world.walls)):
        if o.shape == "box":
            for edge in geometry.box_edges(np.array([o.x, o.y, o.yaw, *o.size])):
                segs.append(tuple(edge))
                seg_style.append((*COLOURS[o.colour], 0.0, o.height, 0.0))
                seg_owner.append(i)
        else:  # trees and people are drawn as two stacked circles
            circle_owner += [i] * (2 if o.kind in ("tree", "person") else 1)
    owner = np.array(seg_owner + circle_owner)
    segs, circles = np.array(segs).reshape(-1, 4), renderer._circles
    seg_len = np.linalg.norm(segs[:, 2:] - segs[:, :2], axis=1)
    style = renderer._style
    edges = segs[:, 2:] - segs[:, :2]
    seg_normals = edges[:, ::-1] * [1.0, -1.0] / np.maximum(seg_len[:, None], 1e-9)
    rows, focal = np.arange(n) + 0.5, renderer.focal
    lateral = (n / 2 - rows) / focal
    angles = np.arctan(lateral)
    below = rows > n / 2
    image = np.empty((n, n, 3))
    t = (rows[~below] / (n / 2))[:, None, None]
    top = np.array(render._CEILING[kind] or (110, 160, 225), dtype=np.float64)
    fog = np.array(render._FOG[kind], dtype=np.float64)
    image[~below] = top * (1 - t) * 0.9 + fog * t
    labels = np.where(below, render.FLOOR, render.SKY)[:, None].repeat(n, axis=1)
    ray_yaw = pose[2] + angles
    dirs = np.stack([np.cos(ray_yaw), np.sin(ray_yaw)], axis=-1)
    light, dark, tile = render._FLOOR[kind]
    fwd = (renderer.camera_height * focal / (rows[below] - n / 2))[:, None]
    local = np.stack([np.broadcast_to(fwd, (len(fwd), n)), fwd * lateral], -1)
    ground = geometry.to_world_frame(local, pose)
    checker = (np.floor(ground[..., 0] / tile) + np.floor(ground[..., 1] / tile)) % 2
    floor = np.where(checker[..., None] > 0, np.array(dark, float), np.array(light, float))
    f = 1.0 - np.exp(-fwd / render._FOG_DISTANCE[kind])
    image[below] = floor * (1 - f[..., None]) + fog * f[..., None]
    seg_t, seg_u = geometry.ray_segment_hits(pose[:2], dirs, segs)
    dist = np.concatenate([seg_t, geometry.ray_circle_hits(pose[:2], dirs, circles)], axis=1)
    order = np.argsort(dist, axis=1)[:, :4]
    cols = np.arange(n)
    for k in range(order.shape[1] - 1, -1, -1):
        idx = order[:, k]
        d = dist[cols, idx]
        hit = np.isfinite(d)
        on_seg, on_circle = hit & (idx < len(segs)), hit & (idx >= len(segs))
        normal = np.zeros((n, 2))
        normal[on_seg] = seg_normals[idx[on_seg]]
        radial = pose[:2] + d[on_circle, None] * dirs[on_circle] - circles[idx[on_circle] - len(segs), :2]
        normal[on_circle] = radial / np.linalg.norm(radial, axis=1, keepdims=True)
        shade = 0.5 + 0.5 * np.abs((normal * dirs).sum(-1))
        along = np.zeros(n)
        along[on_seg] = seg_u[cols[on_seg], idx[on_seg]] * seg_len[idx[on_seg]]
        patterned = on_seg & (style[idx, 5] > 0)
        stripe = np.zeros(n, dtype=bool)
        stripe[patterned] = (along[patterned] / style[idx[patterned], 5]) % 1.0 < 0.12
        shade = np.where(stripe, shade * 0.7, shade)
        depth = np.where(hit, d, 1.0) * np.cos(angles)
        span_top = n / 2 - focal * (style[idx, 4] - renderer.camera_height) / depth
        span_bottom = n / 2 - focal * (style[idx, 3] - renderer.camera_height) / depth
        mask = hit[None, :] & (rows[:, None] >= span_top) & (rows[:, None] < span_bottom)
        f = (1.0 - np.exp(-np.where(hit, d, 0.0) / render._FOG_DISTANCE[kind]))[:, None]
        colour = style[idx, :3] * shade[:, None] * (1 - f) + fog * f
        image = np.where(mask[..., None], colour[None], image)
        labels = np.where(mask, owner[idx][None], labels)
    image = np.clip(image, 0, 255).astype(np.uint8)
    return (image, labels) if surfaces else image


@pytest.mark.parametrize("kind", WORLD_KINDS)
def test_render_matches_painting_spans_exactly(kind, room):
    # The kitchen's flush objects tie with walls: argsort's order of ties must be kept.
    for world in (generate_world(kind, 2), room):
        poses = explore(world, np.random.default_rng(2))[::9]
        for size in (32, 65):
            renderer = Renderer(world, size)
            for pose in poses:
                np.testing.assert_array_equal(renderer.render(pose), _painted(renderer, pose))
            np.testing.assert_array_equal(renderer.render_many(poses, batch=3),
                                          np.stack([renderer.render(p) for p in poses]))


@pytest.mark.parametrize("kind", WORLD_KINDS)
def test_render_surfaces_say_what_each_pixel_shows(kind, room):
    for world in (generate_world(kind, 3), room):
        renderer = Renderer(world, 40)
        poses = explore(world, np.random.default_rng(3))[::11]
        images, surfaces = renderer.render_surfaces(poses, batch=3)
        np.testing.assert_array_equal(images, renderer.render_many(poses))
        for pose, labels in zip(poses, surfaces, strict=True):
            np.testing.assert_array_equal(labels, _painted(renderer, pose, surfaces=True)[1])
        assert surfaces.min() >= render.SKY and surfaces.max() < len(renderer.surfaces)


def test_render_surfaces_name_the_object_ahead(room):
    renderer = Renderer(room, image_size=64)
    _, surfaces = renderer.render_surfaces(np.array([[3.0, 0.0, 0.0]]))  # the blue bin 2 m ahead
    assert renderer.surfaces[surfaces[0, 32, 31]].name == "blue garbage bin"
    assert surfaces[0, 0, 31] == render.SKY and surfaces[0, 63, 31] == render.FLOOR
