import numpy as np
import pytest

from cast_jax.sim import geometry
from cast_jax.sim.constants import CAMERA_FOV, WORLD_KINDS
from cast_jax.sim.explore import explore
from cast_jax.sim.layouts import generate_world
from cast_jax.sim.scene import VISIBLE_RANGE, Sighting, sightings, trajectory_sightings


def _one_by_one(world, pose):
    """sightings as first written, object by object: the vectorised version must give the same."""
    walls = np.array([(*w.start, *w.end) for w in world.walls]).reshape(-1, 4)
    seen = []
    for o in world.objects:
        offset = o.position - pose[:2]
        centre_distance = float(np.linalg.norm(offset))
        bearing = float(geometry.wrap_angle(np.arctan2(offset[1], offset[0]) - pose[2]))
        half_width = np.arcsin(min(1.0, o.extent / max(centre_distance, 1e-6)))
        distance = float(o.distance(pose[None, :2])[0])
        if abs(bearing) - half_width > CAMERA_FOV / 2 or distance > VISIBLE_RANGE:
            continue
        blocked, _ = geometry.ray_segment_hits(pose[:2], (offset / max(centre_distance, 1e-9))[None], walls)
        if blocked.size and blocked.min() < centre_distance - o.extent:
            continue
        seen.append(Sighting(o.id, round(bearing, 4), round(distance, 4)))
    return tuple(sorted(seen, key=lambda s: (s.distance, s.id)))


@pytest.mark.parametrize("kind", WORLD_KINDS)
def test_trajectory_sightings_match_one_pose_at_a_time(kind, room):
    for world in (generate_world(kind, 1), room):
        rng = np.random.default_rng(1)
        xmin, ymin, xmax, ymax = world.bounds
        poses = np.concatenate([explore(world, rng)[::4], np.stack(
            [rng.uniform(xmin, xmax, 20), rng.uniform(ymin, ymax, 20), rng.uniform(-4, 4, 20)], axis=1)])
        expected = tuple(_one_by_one(world, p) for p in poses)
        assert trajectory_sightings(world, poses) == expected
        assert tuple(sightings(world, p) for p in poses) == expected
        assert any(expected)


def test_world_distances_match_geometry(room):
    for world in (room, *(generate_world(kind, 0) for kind in WORLD_KINDS)):
        prim = world._primitives
        rng = np.random.default_rng(0)
        xmin, ymin, xmax, ymax = world.bounds
        points = np.concatenate([prim["circles"][:, :2], prim["segments"][:, :2], np.stack(
            [rng.uniform(xmin - 1, xmax + 1, 200), rng.uniform(ymin - 1, ymax + 1, 200)], axis=1)])
        expected = np.concatenate([geometry.distance_to_segments(points, prim["segments"]),
                                   geometry.distance_to_circles(points, prim["circles"]),
                                   geometry.distance_to_boxes(points, prim["boxes"])], axis=1)
        np.testing.assert_array_equal(world.element_distances(points)[0], expected)
        np.testing.assert_array_equal(world.clearance(points), expected.min(axis=1))
        np.testing.assert_array_equal(world.clearance(points[0]), expected[:1].min(axis=1))
