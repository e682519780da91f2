"""Scene files (`scene.json` next to each trajectory's `traj_data.pkl`) and what they hold.

A scene file is everything a labeler may use about a trajectory besides its images and poses: the
world (walls, objects with kind, colour and pose, named structures), the camera, the dataset's
waypoint spacing and frame rate, and per frame which objects the camera sees, at what bearing
(radians, positive to the left) and distance (metres to the footprint).
"""

from __future__ import annotations

import dataclasses
import json
import pickle
from pathlib import Path

import numpy as np

from cast_jax.sim import geometry
from cast_jax.sim.constants import CAMERA_FOV, CAMERA_HEIGHT, FRAME_RATE, WAYPOINT_SPACING
from cast_jax.sim.world import SceneObject, Structure, Wall, World

SCENE_FORMAT = "cast_jax.sim.scene/1"
VISIBLE_RANGE = 12.0  # metres: objects farther away are not listed as visible


@dataclasses.dataclass(frozen=True)
class Sighting:
    """One object seen in one frame."""

    id: str
    bearing: float  # radians, positive to the left of the camera axis
    distance: float  # metres from the camera to the object's footprint


_SIGHTING_FIELDS = tuple(f.name for f in dataclasses.fields(Sighting))


@dataclasses.dataclass(frozen=True)
class Scene:
    world: World
    frames: tuple[tuple[Sighting, ...], ...]
    waypoint_spacing: float = WAYPOINT_SPACING
    frame_rate: float = FRAME_RATE
    image_size: int = 128
    camera_height: float = CAMERA_HEIGHT
    fov: float = CAMERA_FOV


def _round(values, digits: int = 4) -> list[float]:
    return [round(float(v), digits) for v in values]


def world_to_dict(world: World) -> dict:
    return {
        "kind": world.kind, "seed": world.seed, "bounds": _round(world.bounds),
        "start": _round(world.start), "roles": dict(sorted(world.roles.items())),
        "walls": [{"id": w.id, "start": _round(w.start), "end": _round(w.end),
                   "material": w.material, "height": w.height} for w in world.walls],
        "objects": [{"id": o.id, "kind": o.kind, "colour": o.colour, "x": round(o.x, 4),
                     "y": round(o.y, 4), "yaw": round(o.yaw, 4), "shape": o.shape,
                     "size": _round(o.size), "height": o.height} for o in world.objects],
        "structures": [{"id": s.id, "name": s.name, "members": list(s.members),
                        "guide": [_round(p) for p in s.guide]} for s in world.structures],
    }


def world_from_dict(d: dict) -> World:
    return World(
        kind=d["kind"], seed=int(d["seed"]),
        walls=tuple(Wall(w["id"], tuple(w["start"]), tuple(w["end"]), w["material"], w["height"])
                    for w in d["walls"]),
        objects=tuple(SceneObject(o["id"], o["kind"], o["colour"], o["x"], o["y"], o["yaw"],
                                  o["shape"], tuple(o["size"]), o["height"]) for o in d["objects"]),
        structures=tuple(Structure(s["id"], s["name"], tuple(s["members"]),
                                   tuple(tuple(p) for p in s["guide"])) for s in d["structures"]),
        start=tuple(d["start"]), bounds=tuple(d["bounds"]), roles=dict(d["roles"]),
    )


def sightings(world: World, pose: np.ndarray, fov: float = CAMERA_FOV) -> tuple[Sighting, ...]:
    """Objects inside the field of view, within range and not hidden behind a wall, nearest first."""
    return trajectory_sightings(world, np.asarray(pose, dtype=np.float64)[None], fov)[0]


def trajectory_sightings(world: World, poses: np.ndarray,
                         fov: float = CAMERA_FOV) -> tuple[tuple[Sighting, ...], ...]:
    """`sightings` of each pose (N, 3): the same numbers, computed for all objects and poses at once."""
    walls = np.array([(*w.start, *w.end) for w in world.walls]).reshape(-1, 4)
    if not world.objects:
        return tuple(() for _ in poses)
    centres = np.array([o.position for o in world.objects])
    extents = np.array([o.extent for o in world.objects])
    distances = np.stack([o.distance(poses[:, :2]) for o in world.objects], axis=1)  # (N, O)
    offsets = centres - poses[:, None, :2]
    centre_distances = np.linalg.norm(offsets, axis=-1)
    bearings = geometry.wrap_angle(np.arctan2(offsets[..., 1], offsets[..., 0]) - poses[:, 2:])
    half_widths = np.arcsin(np.minimum(1.0, extents / np.maximum(centre_distances, 1e-6)))
    candidates = ~((np.abs(bearings) - half_widths > fov / 2) | (distances > VISIBLE_RANGE))
    directions = offsets / np.maximum(centre_distances, 1e-9)[..., None]
    frames = []
    for i, pose in enumerate(poses):
        seen = np.nonzero(candidates[i])[0]
        if len(walls) and len(seen):  # a wall nearer than the object's footprint hides it
            blocked, _ = geometry.ray_segment_hits(pose[:2], directions[i, seen], walls)
            seen = seen[blocked.min(axis=1) >= centre_distances[i, seen] - extents[seen]]
        frame = [Sighting(world.objects[j].id, round(float(bearings[i, j]), 4),
                          round(float(distances[i, j]), 4)) for j in seen]
        frames.append(tuple(sorted(frame, key=lambda s: (s.distance, s.id))))
    return tuple(frames)


def scene_to_dict(scene: Scene, extra: dict | None = None) -> dict:
    return {
        "format": SCENE_FORMAT,
        "waypoint_spacing": scene.waypoint_spacing, "frame_rate": scene.frame_rate,
        "image_size": scene.image_size,
        "camera": {"height": scene.camera_height, "fov": round(scene.fov, 6)},
        **(extra or {}),
        "world": world_to_dict(scene.world),
        # dataclasses.asdict's dicts, without its deep copies (thousands of sightings a trajectory).
        "frames": [{"visible": [{f: getattr(s, f) for f in _SIGHTING_FIELDS} for s in frame]}
                   for frame in scene.frames],
    }


def write_scene(path: Path, scene: Scene, extra: dict | None = None) -> None:
    path.write_text(json.dumps(scene_to_dict(scene, extra), indent=1) + "\n")


def read_scene(path: str | Path) -> Scene:
    """Load a scene file; raises ValueError for a file that is not one."""
    d = json.loads(Path(path).read_text())
    if d.get("format") != SCENE_FORMAT:
        raise ValueError(f"{path} is not a {SCENE_FORMAT} scene file")
    return Scene(
        world=world_from_dict(d["world"]),
        frames=tuple(tuple(Sighting(**s) for s in f["visible"]) for f in d["frames"]),
        waypoint_spacing=d["waypoint_spacing"], frame_rate=d["frame_rate"],
        image_size=d["image_size"], camera_height=d["camera"]["height"], fov=d["camera"]["fov"],
    )


def load_trajectory(traj_dir: str | Path) -> tuple[Scene, np.ndarray, np.ndarray]:
    """A generated trajectory's scene, positions (N, 2) and yaws (N,).

    traj_data.pkl is read with pickle, which can run arbitrary code: only load folders you trust.
    """
    traj_dir = Path(traj_dir)
    with open(traj_dir / "traj_data.pkl", "rb") as f:
        data = pickle.load(f)
    return read_scene(traj_dir / "scene.json"), data["position"], data["yaw"]
