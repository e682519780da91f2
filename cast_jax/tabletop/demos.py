"""Scripted pick-and-place demonstrations: the planner driven from randomized starts, rendered and labeled.

Each demonstration draws a scene (1-4 objects, 1-3 vessels, distractors or not), a pick (30%) or put
(70%) goal among its items, a start pose around HOME, and the planner's speed and travel height, all
from its seed. It runs approach, descend, close, lift, (move above the vessel, descend, open, retreat)
and ends with one still step; every step keeps its frame, state, action, phase, subtask and move.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from cast_jax.tabletop import gripper, labels, planner
from cast_jax.tabletop.constants import HOME, IMAGE_SIZE, MAX_TRANSLATION
from cast_jax.tabletop.goals import Goal, describe
from cast_jax.tabletop.render import Renderer
from cast_jax.tabletop.scene import Scene, generate_scene
from cast_jax.tabletop.tasks import START_JITTER

MAX_STEPS = 150  # a demonstration that runs longer is a planner bug


@dataclasses.dataclass(frozen=True, eq=False)
class Demo:
    """One demonstration of T steps: step t is the frame and state before action t.

    frames: (T, S, S, 3) uint8. states, actions: (T, 7) float32 (Bridge layout, see `constants`).
    phases, subtasks, moves: T labels each. start: (6,) the start pose.
    """

    scene: Scene
    goal: Goal
    instruction: str
    start: np.ndarray
    frames: np.ndarray
    states: np.ndarray
    actions: np.ndarray
    phases: tuple[str, ...]
    subtasks: tuple[str, ...]
    moves: tuple[str, ...]
    success: bool

    def __len__(self) -> int:
        return len(self.actions)


def demo_setup(seed: int) -> tuple[Scene, Goal, np.ndarray, planner.PlannerConfig]:
    """The scene, goal, start pose (6,) and planner settings of demonstration `seed`."""
    rng = np.random.default_rng(np.random.SeedSequence([seed, 41]))
    scene = generate_scene(seed, objects=int(rng.integers(1, 5)), vessels=int(rng.integers(1, 4)),
                           distractors=bool(rng.random() < 0.5))
    target = scene.objects[int(rng.integers(len(scene.objects)))]
    vessel = scene.vessels[int(rng.integers(len(scene.vessels)))] if rng.random() < 0.7 else None
    start = HOME + rng.uniform(-START_JITTER, START_JITTER)
    config = planner.PlannerConfig(speed=float(rng.uniform(0.6, 1.0)) * MAX_TRANSLATION,
                                   travel_height=float(rng.uniform(0.14, 0.17)))
    return scene, Goal(target.id, vessel.id if vessel else ""), start, config


def record(scene: Scene, goal: Goal, start: np.ndarray, config: planner.PlannerConfig,
           renderer: Renderer) -> Demo:
    """Run the planner from `start` until its "done" step (included) and keep every step."""
    state = gripper.initial_state(scene, start)
    frames, states, actions, phases, subtasks, moves = [], [], [], [], [], []
    for _ in range(MAX_STEPS):
        action, phase = planner.plan(scene, state, goal, config)
        held = scene.items[state.held].name if state.held != gripper.NOT_HELD else ""
        frames.append(renderer.render(state))
        states.append(state.vector())
        actions.append(action.astype(np.float32))
        phases.append(phase)
        subtasks.append(labels.subtask(scene, goal, phase, held))
        moves.append(labels.move(action, state.gripper))
        if phase == "done":
            break
        state = gripper.step(scene, state, action)
    return Demo(scene, goal, describe(scene, goal), np.asarray(start), np.stack(frames), np.stack(states),
                np.stack(actions), tuple(phases), tuple(subtasks), tuple(moves), goal.achieved(scene, state))


def scripted_demo(seed: int, image_size: int = IMAGE_SIZE) -> Demo:
    """Demonstration `seed` (see the module docstring); equal seeds give equal demonstrations, bit for bit."""
    scene, goal, start, config = demo_setup(seed)
    return record(scene, goal, start, config, Renderer(scene, image_size))
