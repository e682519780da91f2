"""The closed-loop task suite: six pick-and-place tasks, each with and without distractors.

Like the paper's manipulation evaluation: three simple tasks ("pick up the X") and three complex ones
("put the X in/on the Y"). Without distractors the scene holds the target object and one vessel (the
target vessel for a put), so the view alone says what to do; with distractors it holds four objects and
three vessels, among them items of the target's kind in another colour and of its colour in another
kind, so only the instruction says which is meant. Each trial draws its own scene, colours and start
pose from (seed, task, trial).
"""

from __future__ import annotations

import dataclasses
import zlib
from collections.abc import Iterable

import numpy as np

from cast_jax.tabletop.constants import HOME
from cast_jax.tabletop.goals import Goal, describe
from cast_jax.tabletop.scene import ITEM_COLOURS, Scene, generate_scene

CATEGORIES: tuple[str, ...] = ("simple", "complex")
VARIANTS: tuple[str, ...] = ("clean", "distractors")
START_JITTER = np.array([0.04, 0.08, 0.03, 0.0, 0.0, 0.3])  # half-widths around HOME


@dataclasses.dataclass(frozen=True)
class TaskTemplate:
    """A task before its scene exists: what kind of object goes (for a put) into what kind of vessel."""

    name: str  # e.g. "put/block_in_bowl/distractors"
    object_kind: str
    vessel_kind: str  # "" for a pick
    distractors: bool
    max_steps: int

    @property
    def category(self) -> str:
        return "complex" if self.vessel_kind else "simple"

    @property
    def base(self) -> str:
        """The name without its variant, e.g. "put/block_in_bowl"."""
        return self.name.rpartition("/")[0]


@dataclasses.dataclass(frozen=True)
class TaskTrial:
    """One trial of a task: its scene, goal, instruction, start pose (6,) and step budget."""

    task: TaskTemplate
    index: int
    seed: int
    scene: Scene
    goal: Goal
    instruction: str
    start: np.ndarray
    max_steps: int


def _templates() -> dict[str, TaskTemplate]:
    bases = (("pick/block", "block", ""), ("pick/cup", "cup", ""), ("pick/can", "can", ""),
             ("put/block_in_bowl", "block", "bowl"), ("put/cup_on_plate", "cup", "plate"),
             ("put/can_in_basket", "can", "basket"))
    return {f"{base}/{variant}": TaskTemplate(f"{base}/{variant}", obj, vessel, variant == "distractors",
                                              max_steps=90 if vessel else 50)
            for base, obj, vessel in bases for variant in VARIANTS}


TASKS: dict[str, TaskTemplate] = _templates()


def select_tasks(selectors: Iterable[str] | None = None) -> list[str]:
    """Task names matching selectors: a name, a name without variant, a category or a variant; None = all.

    Raises a ValueError naming the unknown selector and what is valid.
    """
    if selectors is None:
        return list(TASKS)
    chosen: list[str] = []
    for sel in (s.strip() for s in selectors):
        matches = [n for n, t in TASKS.items()
                   if sel in (n, t.base, t.category) or sel == VARIANTS[t.distractors]]
        if not matches:
            bases = sorted({t.base for t in TASKS.values()})
            raise ValueError(f"unknown task {sel!r}; use a task name ({', '.join(TASKS)}), a task without its "
                             f"variant ({', '.join(bases)}), a category ({', '.join(CATEGORIES)}) or a variant "
                             f"({', '.join(VARIANTS)})")
        chosen += [m for m in matches if m not in chosen]
    return chosen


def trial_seed(seed: int, name: str, index: int) -> int:
    """The seed of trial `index` of task `name` for an evaluation seed (stable across runs and platforms)."""
    state = np.random.SeedSequence([int(seed), zlib.crc32(name.encode()), int(index), 31]).generate_state(1)
    return int(state[0])


def build_trial(name: str, seed: int, index: int) -> TaskTrial:
    """Trial `index` of task `name`: its scene, goal, instruction and start pose, all from the seeds."""
    if name not in TASKS:
        raise ValueError(f"unknown task {name!r}; known tasks: {', '.join(TASKS)}")
    task = TASKS[name]
    trial = trial_seed(seed, name, index)
    rng = np.random.default_rng(trial)
    target = (task.object_kind, str(rng.choice(ITEM_COLOURS)))
    vessel = (task.vessel_kind, str(rng.choice(ITEM_COLOURS))) if task.vessel_kind else None
    scene = generate_scene(trial, objects=4 if task.distractors else 1, vessels=3 if task.distractors else 1,
                           distractors=task.distractors, target_object=target, target_vessel=vessel)
    goal = Goal(scene.objects[0].id, scene.vessels[0].id if task.vessel_kind else "")
    start = HOME + rng.uniform(-START_JITTER, START_JITTER)
    return TaskTrial(task, index, trial, scene, goal, describe(scene, goal), start, task.max_steps)
