"""Per-step labels in the spirit of the Embodied Chain-of-Thought release: subtasks and moves.

A subtask names the stage of the task ("pick up the red block", "move the red block to the blue
bowl"); a move names what the action does ("move left down", "close gripper"). Both are what the
manipulation atomic policy is conditioned on.
"""

from __future__ import annotations

import numpy as np

from cast_jax.tabletop.constants import GRIPPER_THRESHOLD, MAX_ROTATION, MAX_TRANSLATION
from cast_jax.tabletop.goals import Goal
from cast_jax.tabletop.scene import Scene

MOVE_THRESHOLD = 0.2 * MAX_TRANSLATION  # metres per step along an axis before it counts as moving
TURN_THRESHOLD = 0.2 * MAX_ROTATION
_AXES = (("forward", "backward"), ("left", "right"), ("up", "down"))


def subtask(scene: Scene, goal: Goal, phase: str, held: str = "") -> str:
    """The subtask of a planner phase (see `planner.PHASES`); `held` names what a "drop" lets go of."""
    item = scene.item(goal.object).name
    if phase in ("approach", "descend", "grasp", "lift"):
        return f"pick up the {item}"
    if phase == "drop":
        return f"release the {held}"
    if phase == "done":
        return "stop"
    vessel = scene.item(goal.vessel)
    if phase in ("transport", "lower"):
        return f"move the {item} to the {vessel.name}"
    if phase == "release":
        return f"place the {item} {vessel.spec.preposition} the {vessel.name}"
    if phase == "retreat":
        return f"move away from the {vessel.name}"
    raise ValueError(f"unknown planner phase {phase!r}")


def move(action: np.ndarray, gripper_before: float) -> str:
    """The move primitive of an action (7,) taken with the gripper opening `gripper_before`.

    A gripper that changes state wins ("close gripper" / "open gripper"); otherwise the axes moved
    along, e.g. "move forward left down", then "rotate clockwise"/"rotate counterclockwise" for yaw
    alone, else "stop".
    """
    closing = action[6] < GRIPPER_THRESHOLD
    if closing != (gripper_before < GRIPPER_THRESHOLD):
        return "close gripper" if closing else "open gripper"
    words = [pos if d > 0 else neg for (pos, neg), d in zip(_AXES, action[:3], strict=True) if abs(d) >= MOVE_THRESHOLD]
    if words:
        return "move " + " ".join(words)
    if abs(action[5]) >= TURN_THRESHOLD:
        return "rotate counterclockwise" if action[5] > 0 else "rotate clockwise"
    return "stop"
