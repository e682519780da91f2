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


def _all_moves() -> tuple[str, ...]:
    words = [(pos, neg, None) for pos, neg in _AXES]
    combos = [" ".join(w for w in (a, b, c) if w) for a in words[0] for b in words[1] for c in words[2]]
    return ("close gripper", "open gripper", *(f"move {c}" for c in combos if c), "rotate counterclockwise",
            "rotate clockwise", "stop")


MOVES: tuple[str, ...] = _all_moves()  # every label `move` can give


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


def held_at(scene: Scene, goal: Goal, subtask_label: str) -> str:
    """The id of the object the arm holds when the planner starts `subtask_label` of `goal` ("" for none).

    A segment starts at its first phase: "pick up the X" at the approach (nothing held); "move the X to the
    V" and "place the X ..." with X in the gripper; "stop" ends a pick holding its object and a put holding
    nothing; "release the Y" holds Y.
    """
    if goal.is_put and subtask_label in (subtask(scene, goal, "transport"), subtask(scene, goal, "release")):
        return goal.object
    if not goal.is_put and subtask_label == subtask(scene, goal, "done"):
        return goal.object
    for item in scene.objects:
        if subtask_label == f"release the {item.name}":
            return item.id
    return ""


def lowered_at(scene: Scene, goal: Goal, subtask_label: str) -> bool:
    """Whether the arm is lowered over the goal's vessel when `subtask_label` of `goal` starts (a "place")."""
    return goal.is_put and subtask_label == subtask(scene, goal, "release")


def first_subtask(scene: Scene, goal: Goal, held: str = "", lowered: bool = False) -> str | None:
    """The label of the planner's first step towards `goal` from a decision point holding `held` (an object
    id, "" for none), `lowered` over a vessel or at travel height; None when that goal is to keep holding
    the held object (nothing to do).

    Lowered, the planner first lifts the held object again, which the labels count to picking it up.
    """
    if not held:
        return subtask(scene, goal, "approach")
    if held != goal.object:
        return subtask(scene, goal, "drop", scene.item(held).name)
    if not goal.is_put:
        return None
    return subtask(scene, goal, "lift" if lowered else "transport")


def offered_subtasks(scene: Scene, held: str = "", lowered: bool = False) -> list[str]:
    """Every subtask that starts some goal of the scene from a decision point holding `held` (`lowered` as in
    `first_subtask`): picking up any object when the gripper is empty, else carrying the held object to any
    vessel (lifting it first when lowered) or releasing it."""
    if not held:
        return [subtask(scene, Goal(o.id), "approach") for o in scene.objects]
    item = scene.item(held)
    carry = [subtask(scene, Goal(held), "lift")] if lowered else [
        subtask(scene, Goal(held, v.id), "transport") for v in scene.vessels]
    return [*carry, f"release the {item.name}"]
