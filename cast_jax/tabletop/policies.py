"""The policy interface of the tabletop tasks and the built-in reference policies.

A policy is any callable (image uint8 (S, S, 3), instruction) -> action (7,) in the Bridge layout
(`constants`), called at CONTROL_RATE. Two optional hooks: `reset(trial)` before each trial, and, for
privileged policies only, `observe(scene, state)` before each call. Learned policies use neither; the
oracle uses both. A trained manipulation VLA run becomes one through `cast_jax.policies.tabletop.VLAActFn`.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from cast_jax.tabletop import goals, gripper, planner
from cast_jax.tabletop.constants import (
    GRIPPER_THRESHOLD,
    MAX_ROTATION,
    MAX_TRANSLATION,
)
from cast_jax.tabletop.demos import MAX_STEPS, demo_setup
from cast_jax.tabletop.gripper import ArmState
from cast_jax.tabletop.scene import Scene
from cast_jax.tabletop.tasks import TaskTrial

ActFn = Callable[[np.ndarray, str], np.ndarray]


class OraclePolicy:
    """Privileged: reads the instruction against the true scene and follows `planner.plan`.

    Any pick or put instruction naming the scene's items works, counterfactual ones included; the
    instruction is parsed once per trial and again whenever it changes.
    """

    def __init__(self, config: planner.PlannerConfig | None = None) -> None:
        self.config = config or planner.PlannerConfig()
        self._scene: Scene | None = None
        self._state: ArmState | None = None
        self._parsed: tuple[str, goals.Goal] | None = None

    def reset(self, trial: TaskTrial) -> None:
        self._scene, self._state, self._parsed = trial.scene, None, None

    def observe(self, scene: Scene, state: ArmState) -> None:
        if scene is not self._scene:
            self._parsed = None
        self._scene, self._state = scene, state

    def __call__(self, image: np.ndarray, instruction: str) -> np.ndarray:
        if self._scene is None or self._state is None:
            raise RuntimeError("the oracle needs observe(scene, state) before each call")
        if self._parsed is None or self._parsed[0] != instruction:
            self._parsed = (instruction, goals.parse(self._scene, instruction))
        return planner.plan(self._scene, self._state, self._parsed[1], self.config)[0]


class GuessingOraclePolicy(OraclePolicy):
    """Privileged but deaf to names: reads only whether to pick or put, and guesses which items.

    Each trial it picks one of the scene's objects (and for a put one of its vessels) at random and
    plans for that. Without distractors the guess is forced and right; with them it succeeds about as
    often as chance, which is what a policy that reads the scene but not the instruction can reach.
    """

    def __init__(self, config: planner.PlannerConfig | None = None) -> None:
        super().__init__(config)
        self._guess = (0, 0)  # indices of the object and vessel it plans for

    def reset(self, trial: TaskTrial) -> None:
        super().reset(trial)
        rng = np.random.default_rng(trial.seed)
        self._guess = (int(rng.integers(len(trial.scene.objects))), int(rng.integers(max(1, len(trial.scene.vessels)))))

    def __call__(self, image: np.ndarray, instruction: str) -> np.ndarray:
        if self._scene is None or self._state is None:
            raise RuntimeError("the oracle needs observe(scene, state) before each call")
        objects, vessels = self._scene.objects, self._scene.vessels
        put = instruction.lower().startswith("put") and vessels
        goal = goals.Goal(objects[self._guess[0]].id, vessels[self._guess[1]].id if put else "")
        return planner.plan(self._scene, self._state, goal, self.config)[0]


class RandomPolicy:
    """Uniform random translations and rotations within the limits; the gripper flips now and then."""

    def __init__(self, flip_probability: float = 0.1) -> None:
        self.flip_probability = flip_probability
        self._rng = np.random.default_rng(0)
        self._gripper = 1.0

    def reset(self, trial: TaskTrial) -> None:
        self._rng, self._gripper = np.random.default_rng(trial.seed), 1.0

    def __call__(self, image: np.ndarray, instruction: str) -> np.ndarray:
        if self._rng.random() < self.flip_probability:
            self._gripper = 1.0 - self._gripper
        move = self._rng.uniform(-MAX_TRANSLATION, MAX_TRANSLATION, 3)
        turn = self._rng.uniform(-MAX_ROTATION, MAX_ROTATION, 3)
        return np.array([*move, *turn, self._gripper])


class MeanActionPolicy:
    """Replays one constant action, whatever it sees or is told: by default the demonstrations' mean action.

    The mean is over the scripted demonstrations `0 .. demos - 1` (`demos.demo_setup`, planned without
    rendering), so it is what a model that ignores its inputs would learn from them under a squared loss.
    """

    def __init__(self, action: np.ndarray | None = None, demos: int = 50) -> None:
        self.action = mean_demo_action(demos) if action is None else np.asarray(action, np.float64)

    def __call__(self, image: np.ndarray, instruction: str) -> np.ndarray:
        return self.action.copy()


def mean_demo_action(count: int) -> np.ndarray:
    """The mean (7,) of the planner's actions in the first `count` demonstrations (gripper thresholded)."""
    actions = []
    for seed in range(count):
        scene, goal, start, config = demo_setup(seed)
        state = gripper.initial_state(scene, start)
        for _ in range(MAX_STEPS):
            action, phase = planner.plan(scene, state, goal, config)
            actions.append(action)
            if phase == "done":
                break
            state = gripper.step(scene, state, action)
    mean = np.mean(actions, axis=0)
    mean[6] = 1.0 if mean[6] >= GRIPPER_THRESHOLD else 0.0
    return mean


BUILTIN_POLICIES: dict[str, Callable[[], ActFn]] = {
    "oracle": OraclePolicy,
    "guess": GuessingOraclePolicy,
    "random": RandomPolicy,
    "mean": MeanActionPolicy,
}
