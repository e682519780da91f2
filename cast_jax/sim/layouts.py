"""Seeded procedural layouts for the three world kinds: office hallway, kitchen, park.

Each layout is drawn in a canonical frame (evaluation start at the origin facing +x) with seeded
dimensions, colours, mirroring and jitter, so every seed gives a different world that still holds
what the task suite refers to (recorded in `World.roles`). Objects of one kind never share a
colour within a world, so "the blue garbage bin" always names exactly one object.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import numpy as np

from cast_jax.sim.constants import ROBOT_RADIUS, check_world_kind
from cast_jax.sim.world import SceneObject, Structure, Wall, World


@dataclasses.dataclass(frozen=True)
class KindSpec:
    """Default footprint and appearance of an object kind."""

    shape: str
    size: tuple[float, ...]
    height: float
    colours: tuple[str, ...]


OBJECT_KINDS: dict[str, KindSpec] = {
    "chair": KindSpec("box", (0.25, 0.25), 0.9, ("red", "blue", "green", "yellow", "orange", "purple")),
    "table": KindSpec("box", (0.6, 0.4), 0.75, ("brown", "white", "black", "grey")),
    "garbage bin": KindSpec("circle", (0.25,), 0.8, ("blue", "green", "grey", "black", "yellow", "red")),
    "pillar": KindSpec("circle", (0.3,), 2.6, ("grey", "white")),
    "door": KindSpec("box", (0.5, 0.04), 2.1, ("brown", "red", "blue", "green", "yellow")),
    "couch": KindSpec("box", (1.0, 0.45), 0.8, ("pink", "purple", "blue", "red", "green", "orange")),
    "bench": KindSpec("box", (0.8, 0.25), 0.5, ("brown", "green", "red", "blue", "black")),
    "tree": KindSpec("circle", (0.2,), 3.5, ("green",)),
    "person": KindSpec("circle", (0.22,), 1.7, ("red", "blue", "green", "yellow", "orange")),
    "bush": KindSpec("circle", (0.45,), 0.9, ("green",)),
    "pole": KindSpec("circle", (0.08,), 3.0, ("grey", "black")),
    "counter": KindSpec("box", (1.75, 0.3), 0.9, ("white", "grey", "brown")),
}


class _Builder:
    """Accumulates walls, objects and structures while a layout is drawn; hands out colours."""

    def __init__(self, kind: str, seed: int) -> None:
        self.kind, self.seed = kind, seed
        self.rng = np.random.default_rng(np.random.SeedSequence([seed, _KIND_STREAM[kind]]))
        self.mirror = 1.0 if self.rng.random() < 0.5 else -1.0  # flips the layout left/right
        self.walls: list[Wall] = []
        self.objects: list[SceneObject] = []
        self.structures: list[Structure] = []
        self.roles: dict[str, str] = {}
        self._colours: dict[str, list[str]] = {}

    def u(self, low: float, high: float) -> float:
        return float(self.rng.uniform(low, high))

    def wall(self, x0: float, y0: float, x1: float, y1: float, material: str, **kw) -> str:
        wid = f"wall_{len(self.walls)}"
        m = self.mirror
        self.walls.append(Wall(wid, (x0, m * y0), (x1, m * y1), material, **kw))
        return wid

    def put(
        self, kind: str, x: float, y: float, yaw: float = 0.0, *, role: str | None = None,
        colour: str | None = None, size: tuple[float, ...] | None = None,
    ) -> str:
        spec = OBJECT_KINDS[kind]
        pool = self._colours.setdefault(kind, list(self.rng.permutation(spec.colours)))
        if colour is None:
            colour = pool.pop(0) if len(spec.colours) > 1 else spec.colours[0]
        elif colour in pool:
            pool.remove(colour)
        oid = f"{kind.replace(' ', '_')}_{sum(o.kind == kind for o in self.objects)}"
        self.objects.append(
            SceneObject(oid, kind, colour, x, self.mirror * y, self.mirror * yaw, spec.shape,
                        size or spec.size, spec.height)
        )
        if role:
            self.roles[role] = oid
        return oid

    def structure(self, role: str, name: str, members: list[str], guide: list[tuple[float, float]]):
        sid = f"structure_{len(self.structures)}"
        guide_m = tuple((x, self.mirror * y) for x, y in guide)
        self.structures.append(Structure(sid, name, tuple(members), guide_m))
        self.roles[role] = sid

    def side(self, y: float) -> str:
        """"left" or "right" of the start pose for a canonical-frame lateral coordinate."""
        return "left" if self.mirror * y > 0 else "right"

    def build(self, bounds: tuple[float, float, float, float]) -> World:
        xmin, ymin, xmax, ymax = bounds
        if self.mirror < 0:
            ymin, ymax = -ymax, -ymin
        world = World(self.kind, self.seed, tuple(self.walls), tuple(self.objects),
                      tuple(self.structures), (0.0, 0.0, 0.0), (xmin, ymin, xmax, ymax),
                      dict(self.roles))
        _check_layout(world)
        return world


_KIND_STREAM = {"office": 101, "kitchen": 202, "park": 303}


def office(seed: int) -> World:
    """A straight hallway with a four-way junction, doors, chairs, bins, a pillar and a person."""
    b = _Builder("office", seed)
    hw = b.u(1.4, 1.6)  # half corridor width
    end = b.u(17.0, 19.0)
    junction = b.u(10.5, 11.5)
    bw = 1.2  # half width of the side corridors
    branch = b.u(5.0, 6.0)
    glass_left = b.rng.random() < 0.5
    near = {1.0: "glass wall" if glass_left else "white wall",
            -1.0: "white wall" if glass_left else "glass wall"}
    near_walls = {}
    for s in (1.0, -1.0):
        near_walls[s] = b.wall(-1.5, s * hw, junction - bw, s * hw, near[s])
        b.wall(junction + bw, s * hw, end, s * hw, "grey wall")
        b.wall(junction - bw, s * hw, junction - bw, s * (hw + branch), "brick wall")
        b.wall(junction + bw, s * hw, junction + bw, s * (hw + branch), "brick wall")
        b.wall(junction - bw, s * (hw + branch), junction + bw, s * (hw + branch), "grey wall")
    b.wall(-1.5, -hw, -1.5, hw, "grey wall")
    b.wall(end, -hw, end, hw, "grey wall")
    for s in (1.0, -1.0):
        side = b.side(s)
        b.put("door", b.u(2.0, 3.0), s * (hw - 0.04), role=f"door_{side}")
        b.put("chair", b.u(5.2, 6.0), s * (hw - 0.3), role=f"chair_{side}")
        b.put("garbage bin", b.u(7.6, 8.4), s * (hw - 0.3), role=f"bin_{side}")
        name = near[s]
        b.structure(f"{name.split()[0]}_wall", name, [near_walls[s]],
                    [(0.5, s * (hw - 0.7)), (junction - bw - 0.3, s * (hw - 0.7))])
        b.structure(f"corridor_{side}", f"corridor on the {side}", [],
                    [(junction, s * (hw + 0.3)), (junction, s * (hw + branch - 0.8))])
    b.put("pillar", b.u(3.9, 4.4), b.u(-0.15, 0.15), role="pillar")
    person_side = 1.0 if b.rng.random() < 0.5 else -1.0
    b.put("person", junction + b.u(-0.3, 0.3), person_side * (hw + b.u(1.3, 2.2)), role="person")
    # Clutter past the junction, for exploration data.
    b.put("couch", b.u(13.5, 15.5), hw - 0.5)
    b.put("chair", b.u(13.5, 15.5), -(hw - 0.3))
    b.put("garbage bin", end - 0.5, b.u(-0.6, 0.6))
    return b.build((-1.5, -(hw + branch), end, hw + branch))


def kitchen(seed: int) -> World:
    """A common room with a pillar, tables, couches, rows of chairs, a counter and windows."""
    b = _Builder("kitchen", seed)
    far = b.u(10.5, 11.5)
    hy = b.u(5.2, 5.8)
    windows = b.wall(-1.5, hy, far, hy, "windows")
    b.wall(far, hy, far, -hy, "white wall")
    b.wall(far, -hy, -1.5, -hy, "white wall")
    b.wall(-1.5, -hy, -1.5, hy, "grey wall")
    b.structure("windows", "windows", [windows], [(2.6, hy - 0.7), (5.8, hy - 0.7)])
    b.put("pillar", b.u(4.3, 4.7), b.u(-0.15, 0.15), role="pillar")
    t = 1.0 if b.rng.random() < 0.5 else -1.0
    b.put("table", b.u(4.3, 4.7), t * 1.65, role="table_near_pillar")
    b.put("table", b.u(7.8, 8.3), -1.3, role="table_far")
    for s in (1.0, -1.0):
        b.put("garbage bin", b.u(1.2, 1.8), s * (hy - 0.35), role=f"bin_{b.side(s)}")
        b.put("couch", far - 0.5, s * b.u(2.6, 3.0), yaw=np.pi / 2, role=f"couch_{b.side(s)}")
    rows = [b.put("chair", x, y, colour="black")
            for y in (2.35, 4.15) for x in (6.2, 7.0, 7.8, 8.6)]
    b.structure("chair_rows", "rows of chairs", rows, [(6.0, 3.25), (8.8, 3.25)])
    counter = b.put("counter", b.u(7.0, 7.5), -(hy - 0.3))
    cx = b.objects[-1].x
    b.structure("counter", "counter", [counter], [(cx - 1.4, -(hy - 1.2)), (cx + 1.4, -(hy - 1.2))])
    b.put("person", b.u(6.3, 7.0), -b.u(2.7, 3.1), role="person")
    return b.build((-1.5, -hy, far, hy))


def park(seed: int) -> World:
    """An open park between a building with windows and a hedge, with trees, benches and bins."""
    b = _Builder("park", seed)
    far = b.u(16.0, 18.0)
    hy = b.u(7.0, 8.0)
    windows = b.wall(-2.0, hy, far, hy, "windows", height=6.0)
    hedge = b.wall(far, -hy, -2.0, -hy, "hedge", height=1.4)
    b.wall(far, hy, far, -hy, "hedge", height=1.4)
    b.wall(-2.0, -hy, -2.0, hy, "hedge", height=1.4)
    b.structure("windows", "windows", [windows], [(3.0, hy - 0.7), (7.5, hy - 0.7)])
    b.structure("hedge", "hedge", [hedge], [(3.0, -(hy - 0.7)), (7.5, -(hy - 0.7))])
    b.put("pole", b.u(3.8, 4.3), b.u(-0.15, 0.15), role="pole")
    for s in (1.0, -1.0):
        b.put("garbage bin", b.u(5.8, 6.4), s * b.u(2.0, 2.5), role=f"bin_{b.side(s)}")
        b.put("bench", b.u(8.8, 9.4), s * b.u(3.0, 3.5), role=f"bench_{b.side(s)}")
    t = 1.0 if b.rng.random() < 0.5 else -1.0
    b.put("tree", b.u(3.0, 4.0), t * b.u(4.5, 5.0), role="tree_near")
    b.put("tree", b.u(11.0, 12.0), t * b.u(4.5, 5.0), role="tree_far")
    b.put("person", b.u(7.2, 7.8), b.u(-0.8, 0.8), role="person")
    by = -t * b.u(3.0, 3.6)
    x0 = b.u(12.3, 12.8)
    bushes = [b.put("bush", x0 + 0.9 * i, by) for i in range(4)]
    off = by + np.sign(-by) * 0.95  # guide on the park's centre side of the row
    b.structure("bushes", "bushes", bushes, [(x0 - 0.3, off), (x0 + 3.0, off)])
    return b.build((-2.0, -hy, far, hy))


LAYOUTS: dict[str, Callable[[int], World]] = {"office": office, "kitchen": kitchen, "park": park}


def generate_world(kind: str, seed: int) -> World:
    """The world of `kind` ("office", "kitchen" or "park") for an integer seed."""
    check_world_kind(kind)
    return LAYOUTS[kind](int(seed))


def _check_layout(world: World) -> None:
    """Fail loudly if a layout put objects into each other or the start pose into an obstacle."""
    objs = world.objects
    for i, a in enumerate(objs):
        for c in objs[i + 1:]:
            if c.distance(a.position)[0] == 0.0 or a.distance(c.position)[0] == 0.0:
                raise AssertionError(f"{world.kind} seed {world.seed}: {a.id} overlaps {c.id}")
    if world.clearance(np.array(world.start[:2]))[0] < ROBOT_RADIUS + 0.3:
        raise AssertionError(f"{world.kind} seed {world.seed}: start pose is not clear")
