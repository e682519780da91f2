"""The privileged pick-and-place planner: one 7-D action from the true state and a goal.

It is reactive (a function of the current state alone, no plan kept between calls), so it also
recovers from a policy that drove elsewhere or a counterfactual goal given mid-way. The phases, in
the order a put runs through them:

    approach   move at travel height to above the object (rising first when low and far)
    descend    lower the open gripper around the object
    grasp      close the gripper (the object is grasped in this step)
    lift       raise the object to travel height
    transport  carry it at travel height to above the vessel
    lower      lower it to just above the vessel's rim
    release    open the gripper (the object drops into or onto the vessel)
    retreat    rise back to travel height
    done       hold still (a pick ends here holding the lifted object)
    drop       open the gripper to let go of an object the goal does not name

Translations are capped at `speed` metres per step along their direction; the yaw is turned back
to 0 on the way; the gripper command is 1 (open) or 0 (closed) as in Bridge.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from cast_jax.tabletop.constants import GRIPPER_CLOSED, GRIPPER_OPEN, MAX_ROTATION, MAX_TRANSLATION
from cast_jax.tabletop.goals import Goal
from cast_jax.tabletop.gripper import NOT_HELD, ArmState
from cast_jax.tabletop.scene import Scene

PHASES: tuple[str, ...] = ("approach", "descend", "grasp", "lift", "transport", "lower", "release", "retreat",
                           "done", "drop")
ALIGNED = 0.005  # metres: close enough above a target to go down
AT_HEIGHT = 0.004  # metres: close enough to a target height
RISE_FIRST = 0.03  # metres: this far below travel height and not aligned, rise before moving sideways
RELEASE_CLEARANCE = 0.015  # metres between the rim and a released object's bottom


@dataclasses.dataclass(frozen=True)
class PlannerConfig:
    """How the planner moves: speed (metres per step, at most MAX_TRANSLATION) and travel height."""

    speed: float = MAX_TRANSLATION
    travel_height: float = 0.15  # fingertips; clears every item while carrying the tallest one

    def __post_init__(self) -> None:
        if not 0 < self.speed <= MAX_TRANSLATION:
            raise ValueError(f"speed must lie in (0, {MAX_TRANSLATION}] metres per step, got {self.speed}")


def _toward(tip: np.ndarray, target: np.ndarray, speed: float) -> np.ndarray:
    delta = target - tip
    norm = np.linalg.norm(delta)
    return delta if norm <= speed else delta * (speed / norm)


def _go(state: ArmState, target: np.ndarray, gripper: float, config: PlannerConfig) -> np.ndarray:
    """The action (7,) that moves the fingertips towards `target` (3,) and turns the yaw back to 0."""
    yaw = float(np.clip(-state.pose[5], -MAX_ROTATION, MAX_ROTATION))
    return np.array([*_toward(state.pose[:3], target, config.speed), 0.0, 0.0, yaw, gripper])


def _travel_to(state: ArmState, xy: np.ndarray, phase: str, gripper: float,
               config: PlannerConfig) -> tuple[np.ndarray, str]:
    """Move at travel height to above `xy`, rising first when low and far."""
    tip, high = state.pose[:3], config.travel_height
    low = tip[2] < high - RISE_FIRST and np.linalg.norm(xy - tip[:2]) > 4 * ALIGNED
    target = np.array([*tip[:2], high]) if low else np.array([*xy, high])
    return _go(state, target, gripper, config), phase


def plan(scene: Scene, state: ArmState, goal: Goal, config: PlannerConfig | None = None) -> tuple[np.ndarray, str]:
    """The next action (7,) float64 towards `goal` and its phase (one of PHASES)."""
    config = config or PlannerConfig()
    tip = state.pose[:3]
    index = scene.index(goal.object)
    item, position = scene.items[index], state.positions[index]
    if state.held not in (NOT_HELD, index):
        return _go(state, tip, GRIPPER_OPEN, config), "drop"
    if state.held == NOT_HELD:
        if goal.achieved(scene, state):  # placed: back up to travel height and stay
            if tip[2] < config.travel_height - AT_HEIGHT:
                return _go(state, np.array([*tip[:2], config.travel_height]), GRIPPER_OPEN, config), "retreat"
            return _go(state, tip, GRIPPER_OPEN, config), "done"
        if np.linalg.norm(position[:2] - tip[:2]) > ALIGNED:
            return _travel_to(state, position[:2], "approach", GRIPPER_OPEN, config)
        grasp_height = position[2] + item.spec.height / 2
        if tip[2] > grasp_height + AT_HEIGHT or not state.is_open:  # a closed gripper opens first
            return _go(state, np.array([*position[:2], grasp_height]), GRIPPER_OPEN, config), "descend"
        return _go(state, tip, GRIPPER_CLOSED, config), "grasp"
    if not goal.is_put:
        if tip[2] < config.travel_height - AT_HEIGHT:
            return _go(state, np.array([*tip[:2], config.travel_height]), GRIPPER_CLOSED, config), "lift"
        return _go(state, tip, GRIPPER_CLOSED, config), "done"
    vessel_index = scene.index(goal.vessel)
    vessel, base = scene.items[vessel_index], state.positions[vessel_index]
    if np.linalg.norm(base[:2] - tip[:2]) > ALIGNED:
        low = tip[2] < config.travel_height - RISE_FIRST
        return _travel_to(state, base[:2], "lift" if low else "transport", GRIPPER_CLOSED, config)
    # Fingertips such that the object's bottom hangs RELEASE_CLEARANCE above the rim.
    release_height = base[2] + vessel.spec.height + RELEASE_CLEARANCE - state.grasp_offset[2]
    if tip[2] > release_height + AT_HEIGHT:
        return _go(state, np.array([*base[:2], release_height]), GRIPPER_CLOSED, config), "lower"
    return _go(state, tip, GRIPPER_OPEN, config), "release"
