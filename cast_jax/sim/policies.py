"""The policy interface of the benchmark and its built-in reference policies.

A policy is any callable (image uint8 (H, W, 3), instruction) -> action chunk (horizon, 2) of
per-step (dx, dy) deltas in the robot frame, divided by the waypoint spacing. Two optional hooks:
`reset(trial)` before each trial, and, for privileged policies only, `observe_pose(pose)` before
each call. Learned policies must use neither; the oracle uses both.

Context frames: a policy with an integer attribute `context` = C > 1 (`policy_context`; default 1)
is called as `policy(frames, instruction, image_mask=mask)` instead, with `frames` uint8 (C, H, W, 3)
the trial's last C rendered frames, oldest first and the current one last, and `mask` bool (C,),
False for the frames before the trial's first: those do not exist and are filled with copies of the
first frame. This is what the atomic policy sees in training and in the augmentation pipeline
(cast_jax.data.trajectory.observation_window masks frames before an episode's start; the model hides
masked frames from attention; cast_jax.augment.stages.observation repeats the first frame under a
False mask), so pass the mask on as `AtomicPolicy.sample`'s `image_mask`.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import numpy as np

from cast_jax.sim import geometry
from cast_jax.sim.constants import ACTION_HORIZON, WAYPOINT_SPACING
from cast_jax.sim.planner import Planner, path_ahead
from cast_jax.sim.tasks import BenchmarkTask

ActFn = Callable[..., np.ndarray]  # (image, instruction) -> action chunk; see the module docstring for context


def policy_context(policy: object) -> int:
    """How many frames a policy takes per call: its `context` attribute (>= 1), 1 when it has none."""
    context = getattr(policy, "context", 1)
    if isinstance(context, bool) or not isinstance(context, int | np.integer) or context < 1:
        raise ValueError(f"policy.context must be an int >= 1 (frames per call, the current one included), "
                         f"got {context!r}")
    return int(context)


@dataclasses.dataclass(frozen=True)
class TrialStart:
    """What `reset` is told at the start of a trial."""

    task: BenchmarkTask
    start: np.ndarray  # (3,) pose x, y, yaw
    seed: int


def deltas_along(points: np.ndarray, pose: np.ndarray, spacing: float = WAYPOINT_SPACING) -> np.ndarray:
    """The action chunk (H, 2) that visits world points (H, 2) in order from `pose`."""
    local = geometry.to_robot_frame(points, pose)
    return np.diff(np.concatenate([np.zeros((1, 2)), local]), axis=0) / spacing


class OraclePolicy:
    """Privileged planner: follows a shortest collision-free path to the task's goal, then stops."""

    def __init__(self, horizon: int = ACTION_HORIZON, replan_distance: float = 0.6) -> None:
        self.horizon, self.replan_distance = horizon, replan_distance
        self._planners: dict[tuple[str, int], Planner] = {}
        self._pose = np.zeros(3)

    def _planner(self, task: BenchmarkTask) -> Planner:
        key = (task.world.kind, task.world.seed)
        if key not in self._planners:
            self._planners = {key: Planner(task.world)}  # one world at a time is enough
        return self._planners[key]

    def reset(self, trial: TrialStart) -> None:
        self._task = trial.task
        self._plan(np.asarray(trial.start, dtype=np.float64))

    def _plan(self, pose: np.ndarray) -> None:
        self._path = self._planner(self._task).plan_route(pose, self._task.oracle_goals(pose))
        self._progress = 0

    def observe_pose(self, pose: np.ndarray) -> None:
        self._pose = np.asarray(pose, dtype=np.float64)

    def distance_to_goal(self) -> float:
        """Metres from the last observed pose to the end of the planned route (the task's goal)."""
        return float(np.linalg.norm(self._path[-1] - self._pose[:2]))

    def __call__(self, image: np.ndarray, instruction: str) -> np.ndarray:
        position = self._pose[:2]
        if self.distance_to_goal() < 0.1:
            return np.zeros((self.horizon, 2))
        if np.min(np.linalg.norm(self._path[self._progress:] - position, axis=1)) > self.replan_distance:
            self._plan(self._pose)
        points, self._progress = path_ahead(self._path, position, WAYPOINT_SPACING, self.horizon,
                                            self._progress)
        return deltas_along(points, self._pose)


class ForwardPolicy:
    """Drives straight ahead at nominal speed, whatever it sees or is told."""

    def __init__(self, horizon: int = ACTION_HORIZON) -> None:
        self.horizon = horizon

    def __call__(self, image: np.ndarray, instruction: str) -> np.ndarray:
        return np.tile([1.0, 0.0], (self.horizon, 1))


class RandomPolicy:
    """A random arc per call: speed in [0, 1] of nominal, heading change up to 0.5 rad per step."""

    def __init__(self, horizon: int = ACTION_HORIZON) -> None:
        self.horizon = horizon
        self._rng = np.random.default_rng(0)

    def reset(self, trial: TrialStart) -> None:
        self._rng = np.random.default_rng(trial.seed)

    def __call__(self, image: np.ndarray, instruction: str) -> np.ndarray:
        speed = self._rng.uniform(0.0, 1.0)
        turn = self._rng.uniform(-0.5, 0.5)
        heading = turn * (np.arange(self.horizon) + 0.5)
        return speed * np.stack([np.cos(heading), np.sin(heading)], axis=-1)


BUILTIN_POLICIES: dict[str, Callable[[], ActFn]] = {
    "oracle": OraclePolicy,
    "forward": ForwardPolicy,
    "random": RandomPolicy,
}
