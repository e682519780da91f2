"""The steerability task suite: 27 instructions in three world kinds and three categories.

A task template names a world kind, a category and a builder that, given that kind's world for the
evaluation seed, picks the referent (e.g. which of two chairs), writes the instruction and fixes the
success rule. Instructions are written so that the start view alone does not determine the
behaviour: two chairs of different colours, a pillar to pass on either side, walls on both sides.
"""

from __future__ import annotations

import dataclasses
import zlib
from collections.abc import Callable, Iterable, Sequence

import numpy as np

from cast_jax.sim import detectors
from cast_jax.sim.constants import WAYPOINT_SPACING, WORLD_KINDS
from cast_jax.sim.layouts import generate_world
from cast_jax.sim.planner import Goal, Planner
from cast_jax.sim.world import World

CATEGORIES: tuple[str, ...] = ("object", "referential", "continuous")


@dataclasses.dataclass(frozen=True)
class Rule:
    """A success rule: `detector` is "reached", "beside" or "along" (see `detectors`)."""

    detector: str
    target: str = ""
    side: str = ""
    structures: tuple[str, ...] = ()
    allow_target_contact: bool = False

    def check(self, world: World, rollout: detectors.Rollout) -> bool:
        if self.detector == "reached":
            return detectors.reached(world, rollout, self.target,
                                     allow_target_contact=self.allow_target_contact)
        if self.detector == "beside":
            return detectors.beside(world, rollout, self.target, self.side)
        if self.detector == "along":
            return detectors.along(world, rollout, self.structures)
        raise ValueError(f"unknown detector {self.detector!r}")


@dataclasses.dataclass(frozen=True)
class BenchmarkTask:
    """One task in one world: what to say, how success is judged, how long a trial may take."""

    name: str
    category: str
    instruction: str
    world: World
    rule: Rule
    max_steps: int

    @property
    def kind(self) -> str:
        return self.world.kind

    def oracle_goals(self, start: np.ndarray) -> list[Goal]:
        """The privileged planner's route for a trial starting at pose `start` (x, y, yaw)."""
        rule, world = self.rule, self.world
        if rule.detector == "reached":
            return [Goal.near(rule.target, 0.25, 0.4)]
        if rule.detector == "beside":
            target = world.object(rule.target)
            forward = target.position - np.asarray(start)[:2]
            forward /= np.linalg.norm(forward)
            left = np.array([-forward[1], forward[0]]) * (1.0 if rule.side == "left" else -1.0)
            return [Goal.at(target.position + left * (target.extent + 0.55), 0.15)]
        guide = world.structure(rule.structures[0]).guide
        return [Goal.at(point, 0.2) for point in guide]


@dataclasses.dataclass(frozen=True)
class BenchmarkTaskTemplate:
    """A task before its world exists: `build` picks the referent, instruction and rule."""

    name: str
    kind: str
    category: str
    build: Callable[[World, np.random.Generator], tuple[str, Rule]]


def _side_of(world: World, point: Sequence[float]) -> str:
    """Which side of the canonical start pose a world point lies on."""
    return "left" if point[1] - world.start[1] > 0 else "right"


def _pick_side(rng: np.random.Generator) -> str:
    return "left" if rng.random() < 0.5 else "right"


def _reach_coloured(role: str, kind: str):
    def build(world: World, rng: np.random.Generator) -> tuple[str, Rule]:
        target = world.object(world.role(f"{role}_{_pick_side(rng)}"))
        return f"move to the {target.colour} {kind}", Rule("reached", target.id,
                                                            allow_target_contact=True)
    return build


def _reach(role: str, instruction: str, *, contact: bool):
    def build(world: World, rng: np.random.Generator) -> tuple[str, Rule]:
        return instruction, Rule("reached", world.role(role), allow_target_contact=contact)
    return build


def _beside(role: str, side: str):
    def build(world: World, rng: np.random.Generator) -> tuple[str, Rule]:
        target = world.object(world.role(role))
        return f"move to the {side} of the {target.kind}", Rule("beside", target.id, side=side)
    return build


def _along(role: str, phrase: str, *, say_side: bool = False):
    def build(world: World, rng: np.random.Generator) -> tuple[str, Rule]:
        structure = world.structure(world.role(role))
        text = f"move {phrase} the {structure.name}"
        if say_side:
            text += f" on the {_side_of(world, np.mean(structure.guide, axis=0))}"
        return text, Rule("along", structures=(structure.id,))
    return build


def _corridor(world: World, rng: np.random.Generator) -> tuple[str, Rule]:
    side = _pick_side(rng)
    return f"move along the corridor on the {side}", Rule(
        "along", structures=(world.role(f"corridor_{side}"),))


_TEMPLATES: tuple[tuple[str, str, str, Callable], ...] = (
    ("office", "object", "chair", _reach_coloured("chair", "chair")),
    ("office", "object", "garbage_bin", _reach_coloured("bin", "garbage bin")),
    ("office", "object", "person", _reach("person", "move to the person", contact=True)),
    ("office", "referential", "left_of_pillar", _beside("pillar", "left")),
    ("office", "referential", "right_of_pillar", _beside("pillar", "right")),
    ("office", "referential", "door_on_right",
     _reach("door_right", "move to the door on the right", contact=False)),
    ("office", "continuous", "glass_wall", _along("glass_wall", "along", say_side=True)),
    ("office", "continuous", "white_wall", _along("white_wall", "along", say_side=True)),
    ("office", "continuous", "side_corridor", _corridor),
    ("kitchen", "object", "garbage_bin", _reach_coloured("bin", "garbage bin")),
    ("kitchen", "object", "couch", _reach_coloured("couch", "couch")),
    ("kitchen", "object", "person", _reach("person", "move to the person", contact=True)),
    ("kitchen", "referential", "left_of_pillar", _beside("pillar", "left")),
    ("kitchen", "referential", "right_of_pillar", _beside("pillar", "right")),
    ("kitchen", "referential", "table_next_to_pillar",
     _reach("table_near_pillar", "move to the table next to the pillar", contact=False)),
    ("kitchen", "continuous", "chair_rows", _along("chair_rows", "between")),
    ("kitchen", "continuous", "windows", _along("windows", "along")),
    ("kitchen", "continuous", "counter", _along("counter", "along")),
    ("park", "object", "garbage_bin", _reach_coloured("bin", "garbage bin")),
    ("park", "object", "person", _reach("person", "move to the person", contact=True)),
    ("park", "object", "bench", _reach_coloured("bench", "bench")),
    ("park", "referential", "left_of_pole", _beside("pole", "left")),
    ("park", "referential", "right_of_pole", _beside("pole", "right")),
    ("park", "referential", "far_tree", _reach("tree_far", "move to the far tree", contact=False)),
    ("park", "continuous", "bushes", _along("bushes", "along")),
    ("park", "continuous", "windows", _along("windows", "along")),
    ("park", "continuous", "hedge", _along("hedge", "along")),
)

TASKS: dict[str, BenchmarkTaskTemplate] = {
    f"{kind}/{short}": BenchmarkTaskTemplate(f"{kind}/{short}", kind, category, build)
    for kind, category, short, build in _TEMPLATES
}


def select_tasks(selectors: Iterable[str] | None = None) -> list[str]:
    """Task names matching selectors: a full name, a world kind or a category; None means all.

    Raises a ValueError naming the unknown selector and what is valid.
    """
    if selectors is None:
        return list(TASKS)
    chosen: list[str] = []
    for sel in selectors:
        sel = sel.strip()
        if sel in TASKS:
            matches = [sel]
        elif sel in WORLD_KINDS:
            matches = [n for n, t in TASKS.items() if t.kind == sel]
        elif sel in CATEGORIES:
            matches = [n for n, t in TASKS.items() if t.category == sel]
        else:
            raise ValueError(
                f"unknown task {sel!r}; use a task name ({', '.join(TASKS)}), "
                f"a world kind ({', '.join(WORLD_KINDS)}) or a category ({', '.join(CATEGORIES)})"
            )
        chosen += [m for m in matches if m not in chosen]
    if not chosen:
        raise ValueError("no tasks selected")
    return chosen


def task_seed(seed: int, name: str) -> int:
    """The world seed of a task for an evaluation seed (stable across runs and platforms)."""
    state = np.random.SeedSequence([int(seed), zlib.crc32(name.encode()), 7]).generate_state(1)
    return int(state[0])


def build_benchmark_task(name: str, seed: int = 0) -> BenchmarkTask:
    """Instantiate a task: its world for evaluation seed `seed`, instruction, success rule and step budget."""
    return build_task_in_world(name, task_seed(seed, name))


def build_task_in_world(name: str, world_seed: int) -> BenchmarkTask:
    """The task `name` in the world of `world_seed` (the benchmark's worlds are `task_seed`'s; other seeds give
    worlds of the same kind for training data, e.g. `cast_jax.sim.demonstrations`)."""
    if name not in TASKS:
        raise ValueError(f"unknown task {name!r}; known tasks: {', '.join(TASKS)}")
    template = TASKS[name]
    world = generate_world(template.kind, world_seed)
    rng = np.random.default_rng(world_seed)
    instruction, rule = template.build(world, rng)
    task = BenchmarkTask(name, template.category, instruction, world, rule, max_steps=0)
    route = Planner(world).plan_route(np.array(world.start), task.oracle_goals(np.array(world.start)))
    length = float(np.linalg.norm(np.diff(route, axis=0), axis=1).sum())
    return dataclasses.replace(task, max_steps=int(1.5 * length / WAYPOINT_SPACING) + 24)
