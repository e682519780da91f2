"""The world model: walls, coloured objects and named structures, plus their collision geometry.

A `World` is an immutable description; `cast_jax.sim.layouts` builds one per kind from a seed.
Distances are to an object's footprint (0 inside it), so "within 0.5 m of the chair" means the
robot's centre is at most 0.5 m from the chair's outline.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Iterable

import numpy as np

from cast_jax.sim import geometry
from cast_jax.sim.constants import ROBOT_RADIUS, check_world_kind

# Colour names used in instructions, with the RGB the renderer paints them in.
COLOURS: dict[str, tuple[int, int, int]] = {
    "red": (200, 40, 40),
    "blue": (40, 80, 210),
    "green": (40, 160, 60),
    "yellow": (230, 200, 40),
    "orange": (240, 130, 30),
    "purple": (130, 50, 170),
    "pink": (240, 120, 180),
    "black": (35, 35, 35),
    "white": (235, 235, 230),
    "grey": (130, 130, 135),
    "brown": (120, 75, 40),
    "teal": (30, 150, 150),
}

# Wall materials: rendered colour and the pattern period along the wall (metres, 0 = plain).
MATERIALS: dict[str, tuple[tuple[int, int, int], float]] = {
    "white wall": ((225, 222, 210), 0.0),
    "glass wall": ((140, 195, 215), 1.2),
    "grey wall": ((140, 140, 145), 0.0),
    "brick wall": ((165, 85, 60), 0.4),
    "windows": ((110, 160, 205), 1.0),
    "hedge": ((45, 115, 45), 0.3),
}


@dataclasses.dataclass(frozen=True)
class Wall:
    """A straight, vertical wall segment from `start` to `end` (metres)."""

    id: str
    start: tuple[float, float]
    end: tuple[float, float]
    material: str
    height: float = 2.6


@dataclasses.dataclass(frozen=True)
class SceneObject:
    """A named, coloured object standing on the floor.

    `shape` is "circle" (size = (radius,)) or "box" (size = (half_length, half_width) along the
    object's yaw). Every object is solid: the robot collides with its footprint.
    """

    id: str
    kind: str
    colour: str
    x: float
    y: float
    yaw: float
    shape: str
    size: tuple[float, ...]
    height: float

    @property
    def name(self) -> str:
        """E.g. "blue garbage bin"."""
        return f"{self.colour} {self.kind}"

    @property
    def position(self) -> np.ndarray:
        return np.array([self.x, self.y])

    @property
    def extent(self) -> float:
        """Radius of the smallest disc around the centre that holds the footprint."""
        return self.size[0] if self.shape == "circle" else float(np.hypot(*self.size))

    def distance(self, points: np.ndarray) -> np.ndarray:
        """Distance (N,) from points (N, 2) to this object's footprint; 0 inside."""
        points = np.atleast_2d(points)
        if self.shape == "circle":
            return geometry.distance_to_circles(points, np.array([[self.x, self.y, self.size[0]]]))[:, 0]
        box = np.array([[self.x, self.y, self.yaw, *self.size]])
        return geometry.distance_to_boxes(points, box)[:, 0]


@dataclasses.dataclass(frozen=True)
class Structure:
    """A named group of walls and/or objects ("the glass wall", "the rows of chairs").

    `guide` is a polyline (metres) that runs along the structure at a comfortable distance; the
    privileged planner follows it. A structure without members (a corridor) is its guide line.
    """

    id: str
    name: str
    members: tuple[str, ...]
    guide: tuple[tuple[float, float], ...]


@dataclasses.dataclass(frozen=True)
class World:
    """One generated world. `start` is the canonical evaluation start pose (x, y, yaw)."""

    kind: str
    seed: int
    walls: tuple[Wall, ...]
    objects: tuple[SceneObject, ...]
    structures: tuple[Structure, ...]
    start: tuple[float, float, float]
    bounds: tuple[float, float, float, float]  # xmin, ymin, xmax, ymax
    roles: dict[str, str]  # layout role ("pillar", "chair_left", ...) -> object or structure id

    def __post_init__(self) -> None:
        check_world_kind(self.kind)
        ids = [w.id for w in self.walls] + [o.id for o in self.objects]
        ids += [s.id for s in self.structures]
        if len(set(ids)) != len(ids):
            raise ValueError("world element ids must be unique")

    @functools.cached_property
    def _by_id(self) -> dict[str, Wall | SceneObject | Structure]:
        return {e.id: e for e in (*self.walls, *self.objects, *self.structures)}

    def object(self, object_id: str) -> SceneObject:
        element = self._by_id.get(object_id)
        if not isinstance(element, SceneObject):
            raise KeyError(f"no object {object_id!r} in this {self.kind} world")
        return element

    def structure(self, structure_id: str) -> Structure:
        element = self._by_id.get(structure_id)
        if not isinstance(element, Structure):
            raise KeyError(f"no structure {structure_id!r} in this {self.kind} world")
        return element

    def role(self, role: str) -> str:
        if role not in self.roles:
            raise KeyError(f"{self.kind} world has no role {role!r}; roles: {sorted(self.roles)}")
        return self.roles[role]

    # -- collision geometry -------------------------------------------------------------------

    @functools.cached_property
    def _primitives(self) -> dict[str, np.ndarray]:
        """Footprint primitives as arrays, each with the index of its owner element."""
        segs = [(*w.start, *w.end) for w in self.walls]
        seg_owner = [w.id for w in self.walls]
        circles = [(o.x, o.y, o.size[0]) for o in self.objects if o.shape == "circle"]
        circle_owner = [o.id for o in self.objects if o.shape == "circle"]
        boxes = [(o.x, o.y, o.yaw, *o.size) for o in self.objects if o.shape == "box"]
        box_owner = [o.id for o in self.objects if o.shape == "box"]
        return {
            "segments": np.array(segs, dtype=np.float64).reshape(-1, 4),
            "circles": np.array(circles, dtype=np.float64).reshape(-1, 3),
            "boxes": np.array(boxes, dtype=np.float64).reshape(-1, 5),
            "owners": np.array(seg_owner + circle_owner + box_owner, dtype=object),
        }

    @functools.cached_property
    def _planar(self) -> dict[str, np.ndarray]:
        """Per-primitive terms of the distance functions, one row per axis (see `_distance_groups`).

        A circle is a segment of length zero (its distance is then exactly the one to its centre)
        less its radius: segments and circles are one group, with radius 0 for the segments.
        """
        prim = self._primitives
        circles, boxes = prim["circles"], prim["boxes"]
        segs = np.concatenate([prim["segments"], np.tile(circles[:, :2], 2)])
        ab = segs[:, 2:] - segs[:, :2]
        return {
            "seg_a": segs[:, :2].T.copy(), "seg_ab": ab.T.copy(),
            "seg_denom": np.maximum((ab * ab).sum(-1), 1e-12),
            "seg_r": np.concatenate([np.zeros(len(prim["segments"])), circles[:, 2]]),
            "box_c": boxes[:, :2].T.copy(), "box_cos": np.cos(boxes[:, 2]), "box_sin": np.sin(boxes[:, 2]),
            "box_h": boxes[:, 3:].T.copy(),
        }

    def _distance_groups(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Distances (N, S + C), (N, B) from points (N, 2) to the segments and circles, and boxes.

        Exactly geometry.distance_to_segments / _circles / _boxes, but per axis (numpy is slow on
        operands with a length-2 last axis), with the per-primitive terms precomputed and circles
        folded into the segments: fewer numpy calls for the explorer's many small collision checks.
        """
        q = self._planar
        px, py = np.atleast_2d(np.asarray(points, dtype=np.float64)).T[:, :, None]
        (ax, ay), (abx, aby) = q["seg_a"], q["seg_ab"]
        t = np.clip(((px - ax) * abx + (py - ay) * aby) / q["seg_denom"], 0.0, 1.0)
        dx, dy = px - (ax + t * abx), py - (ay + t * aby)
        segments = np.maximum(np.sqrt(dx * dx + dy * dy) - q["seg_r"], 0.0)  # np.linalg.norm's arithmetic
        dx, dy, c, s = px - q["box_c"][0], py - q["box_c"][1], q["box_cos"], q["box_sin"]
        local_x = np.abs(dx * c + dy * s) - q["box_h"][0]
        local_y = np.abs(-dx * s + dy * c) - q["box_h"][1]
        boxes = np.hypot(np.maximum(local_x, 0.0), np.maximum(local_y, 0.0))
        return segments, boxes

    def element_distances(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Distances (N, E) from points (N, 2) to every wall and object, and the owners (E,)."""
        return np.concatenate(self._distance_groups(points), axis=1), self._primitives["owners"]

    def clearance(self, points: np.ndarray, ignore: Iterable[str] = ()) -> np.ndarray:
        """Distance (N,) from each point to the nearest wall or object not in `ignore`."""
        ignore = set(ignore)
        if ignore:
            d, owners = self.element_distances(points)
            d = d[:, [o not in ignore for o in owners]]
            return d.min(axis=1) if d.shape[1] else np.full(len(d), np.inf)
        nearest = [d.min(axis=1) for d in self._distance_groups(points) if d.shape[1]]
        return np.minimum.reduce(nearest) if nearest else np.full(len(np.atleast_2d(points)), np.inf)

    def collisions(self, points: np.ndarray, radius: float = ROBOT_RADIUS) -> list[str | None]:
        """Per point (N, 2), the id of an element a robot disc there would touch, or None."""
        d, owners = self.element_distances(points)
        nearest = d.argmin(axis=1)
        return [owners[j] if d[i, j] < radius else None for i, j in enumerate(nearest)]

    def distance_to(self, element_id: str, points: np.ndarray) -> np.ndarray:
        """Distance (N,) from points (N, 2) to a wall, object or (nearest member of) a structure."""
        element = self._by_id.get(element_id)
        if element is None:
            raise KeyError(f"no element {element_id!r} in this {self.kind} world")
        if isinstance(element, Structure):
            if not element.members:
                line = np.array(element.guide)
                segs = np.concatenate([line[:-1], line[1:]], axis=1)
                return geometry.distance_to_segments(np.atleast_2d(points), segs).min(axis=1)
            return np.min([self.distance_to(m, points) for m in element.members], axis=0)
        if isinstance(element, Wall):
            seg = np.array([[*element.start, *element.end]])
            return geometry.distance_to_segments(np.atleast_2d(points), seg)[:, 0]
        return element.distance(points)

    def objects_of_kind(self, kind: str) -> list[SceneObject]:
        return [o for o in self.objects if o.kind == kind]

    def reference(self, obj: SceneObject) -> str | None:
        """The shortest unambiguous noun phrase for an object, or None if colour and kind tie."""
        same_kind = self.objects_of_kind(obj.kind)
        if len(same_kind) == 1:
            return f"the {obj.kind}"
        if sum(o.colour == obj.colour for o in same_kind) == 1:
            return f"the {obj.name}"
        return None
