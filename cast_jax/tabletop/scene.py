"""Table scenes: named, coloured graspable objects and vessels, and their seeded generation.

An `Item` is a rigid, upright shape standing on the table: a box (half sizes along x and y) or a
vertical cylinder (radius). Objects can be grasped; vessels cannot, and receive what is released
above them. A scene never holds two items with the same name ("red block"), so an instruction names
exactly one; with distractors it holds items that share the target's kind or its colour, so neither
alone says which one is meant.
"""

from __future__ import annotations

import dataclasses
import functools

import numpy as np

from cast_jax.tabletop.constants import PLACEMENT_HIGH, PLACEMENT_LOW


@dataclasses.dataclass(frozen=True)
class Kind:
    """What every item of a kind shares: role, shape, size, and for vessels where things rest."""

    role: str  # "object" or "vessel"
    shape: str  # "box" or "cylinder"
    size: tuple[float, ...]  # (half_x, half_y) or (radius,)
    height: float
    preposition: str = ""  # vessels: "in" or "on" ("put the block in the bowl")
    floor: float = 0.0  # vessels: height of the surface released objects rest on


KINDS: dict[str, Kind] = {
    "block": Kind("object", "box", (0.02, 0.02), 0.04),
    "cup": Kind("object", "cylinder", (0.022,), 0.06),
    "can": Kind("object", "cylinder", (0.018,), 0.075),
    "bowl": Kind("vessel", "cylinder", (0.055,), 0.04, "in", 0.008),
    "plate": Kind("vessel", "cylinder", (0.06,), 0.012, "on", 0.012),
    "basket": Kind("vessel", "box", (0.055, 0.045), 0.035, "in", 0.006),
}
OBJECT_KINDS: tuple[str, ...] = tuple(k for k, v in KINDS.items() if v.role == "object")
VESSEL_KINDS: tuple[str, ...] = tuple(k for k, v in KINDS.items() if v.role == "vessel")
ITEM_COLOURS: tuple[str, ...] = ("red", "green", "blue", "yellow", "orange", "purple", "pink", "teal")
PLACEMENT_GAP = 0.02  # metres of free table between two items' outlines


@dataclasses.dataclass(frozen=True)
class Item:
    """One item where the scene starts: centre (x, y) of its footprint on the table."""

    id: str
    kind: str
    colour: str
    x: float
    y: float

    @property
    def name(self) -> str:
        """E.g. "red block"."""
        return f"{self.colour} {self.kind}"

    @property
    def spec(self) -> Kind:
        return KINDS[self.kind]

    @property
    def is_vessel(self) -> bool:
        return self.spec.role == "vessel"

    @property
    def extent(self) -> float:
        """Radius of the smallest disc around the centre that holds the footprint."""
        return float(np.hypot(*self.spec.size)) if self.spec.shape == "box" else self.spec.size[0]


@dataclasses.dataclass(frozen=True)
class Scene:
    """The items on the table, objects first; `seed` is what generated it (-1: built by hand)."""

    items: tuple[Item, ...]
    seed: int = -1

    def __post_init__(self) -> None:
        names = [i.name for i in self.items]
        if len(set(names)) != len(names) or len({i.id for i in self.items}) != len(self.items):
            raise ValueError(f"item ids and names must be unique in a scene, got {names}")

    @functools.cached_property
    def _index(self) -> dict[str, int]:
        return {i.id: n for n, i in enumerate(self.items)}

    def index(self, item_id: str) -> int:
        if item_id not in self._index:
            raise KeyError(f"no item {item_id!r} in this scene; items: {sorted(self._index)}")
        return self._index[item_id]

    def item(self, item_id: str) -> Item:
        return self.items[self.index(item_id)]

    @property
    def objects(self) -> tuple[Item, ...]:
        return tuple(i for i in self.items if not i.is_vessel)

    @property
    def vessels(self) -> tuple[Item, ...]:
        return tuple(i for i in self.items if i.is_vessel)

    def start_positions(self) -> np.ndarray:
        """(N, 3) float64: every item's footprint centre on the table, z = 0 (its bottom)."""
        return np.array([[i.x, i.y, 0.0] for i in self.items], dtype=np.float64).reshape(-1, 3)


def scene_to_dict(scene: Scene) -> dict:
    return {"seed": scene.seed, "items": [
        {"id": i.id, "kind": i.kind, "colour": i.colour, "x": i.x, "y": i.y}
        for i in scene.items]}


def scene_from_dict(d: dict) -> Scene:
    return Scene(tuple(Item(**i) for i in d["items"]), int(d["seed"]))


def _names(
    rng: np.random.Generator, kinds: tuple[str, ...], count: int, target: tuple[str, str] | None,
    distractors: bool,
) -> list[tuple[str, str]]:
    """`count` distinct (kind, colour) pairs; the first is `target` (or random).

    With distractors and count >= 3, the second shares the first's kind and the third its colour.
    """
    first = target or (str(rng.choice(kinds)), str(rng.choice(ITEM_COLOURS)))
    chosen = [first]
    if distractors and count >= 2:
        chosen.append((first[0], str(rng.choice([c for c in ITEM_COLOURS if c != first[1]]))))
    if distractors and count >= 3:
        chosen.append((str(rng.choice([k for k in kinds if k != first[0]])), first[1]))
    while len(chosen) < count:
        pair = (str(rng.choice(kinds)), str(rng.choice(ITEM_COLOURS)))
        if pair not in chosen and (distractors or pair[0] != first[0]):
            chosen.append(pair)
    return chosen


def _place(rng: np.random.Generator, extents: list[float], attempts: int = 200) -> np.ndarray | None:
    """Footprint centres (N, 2) in the placement area, outlines at least PLACEMENT_GAP apart, or None."""
    low, high = np.array(PLACEMENT_LOW), np.array(PLACEMENT_HIGH)
    placed: list[np.ndarray] = []
    for extent in extents:
        for _ in range(attempts):
            p = rng.uniform(low + extent, high - extent)
            gaps = [np.linalg.norm(p - q) - extent - e for q, e in zip(placed, extents[:len(placed)], strict=True)]
            if all(gap >= PLACEMENT_GAP for gap in gaps):
                placed.append(p)
                break
        else:
            return None
    return np.array(placed)


def generate_scene(
    seed: int, *, objects: int = 3, vessels: int = 2, distractors: bool = True,
    target_object: tuple[str, str] | None = None, target_vessel: tuple[str, str] | None = None,
) -> Scene:
    """A seeded scene: `objects` objects then `vessels` vessels, the targets first of each.

    Args:
        seed: equal seeds (and arguments) give equal scenes.
        distractors: when False no other item shares the target object's or vessel's kind, so the
            view alone says which is meant.
        target_object, target_vessel: (kind, colour) of the first object / vessel; random if None.
    """
    if objects < 1 or vessels < 0 or objects > 6 or vessels > 3:
        raise ValueError(f"a scene holds 1..6 objects and 0..3 vessels, got {objects} and {vessels}")
    rng = np.random.default_rng(np.random.SeedSequence([seed, 23]))
    pairs = _names(rng, OBJECT_KINDS, objects, target_object, distractors)
    if vessels:
        pairs += _names(rng, VESSEL_KINDS, vessels, target_vessel, distractors)
    extents = [Item("", kind, colour, 0.0, 0.0).extent for kind, colour in pairs]
    # Largest first: they are the hardest to fit.
    order = sorted(range(len(pairs)), key=lambda n: -extents[n])
    for _ in range(100):
        centres = _place(rng, [extents[n] for n in order])
        if centres is not None:
            break
    else:
        raise ValueError(f"could not place {len(pairs)} items on the table (seed {seed})")
    xy = np.empty((len(pairs), 2))
    xy[order] = centres
    # Rounded to 0.01 mm so that a scene file holds the scene exactly.
    items = tuple(Item(f"{kind}_{colour}", kind, colour, round(float(x), 5), round(float(y), 5))
                  for (kind, colour), (x, y) in zip(pairs, xy, strict=True))
    return Scene(items, seed)
