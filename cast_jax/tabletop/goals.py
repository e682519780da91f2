"""What an instruction asks for, as a `Goal`, both ways: writing instructions and reading them; and
which other goals a scene affords (the counterfactual tasks an oracle labeler proposes).

The tasks, the oracle and the scripted demonstrations all speak through here, so an instruction the
oracle reads (a counterfactual one included) means exactly what the task that wrote it checks.
"""

from __future__ import annotations

import dataclasses
import re

from cast_jax.errors import InputError
from cast_jax.tabletop import detectors
from cast_jax.tabletop.gripper import ArmState
from cast_jax.tabletop.scene import Item, Scene


class InstructionError(InputError, ValueError):
    """An instruction that names no object of the scene, or names it ambiguously."""


@dataclasses.dataclass(frozen=True)
class Goal:
    """Pick up `object` (an item id), or with `vessel` put it there."""

    object: str
    vessel: str = ""

    @property
    def is_put(self) -> bool:
        return bool(self.vessel)

    def achieved(self, scene: Scene, state: ArmState) -> bool:
        if self.is_put:
            return detectors.placed(scene, state, self.object, self.vessel)
        return detectors.picked_up(scene, state, self.object)


def describe(scene: Scene, goal: Goal) -> str:
    """The instruction for a goal: "pick up the red block", "put the red block in the blue bowl"."""
    item = scene.item(goal.object)
    if not goal.is_put:
        return f"pick up the {item.name}"
    vessel = scene.item(goal.vessel)
    return f"put the {item.name} {vessel.spec.preposition} the {vessel.name}"


def _mentions(scene: Scene, text: str) -> list[tuple[int, Item]]:
    """(position in text, item) for each item named by "colour kind", or by its kind alone when unique."""
    found = []
    for item in scene.items:
        match = re.search(rf"\b{item.colour} {item.kind}\b", text)
        if match is None and sum(i.kind == item.kind for i in scene.items) == 1:
            match = re.search(rf"\b{item.kind}\b", text)
        if match is not None:
            found.append((match.start(), item))
    return sorted(found, key=lambda m: m[0])


def parse(scene: Scene, instruction: str) -> Goal:
    """The goal of a pick or put instruction in this scene: its first object named, then a vessel if any.

    Raises InstructionError when the instruction names no object of the scene.
    """
    mentions = _mentions(scene, instruction.lower())
    objects = [item for _, item in mentions if not item.is_vessel]
    vessels = [item for _, item in mentions if item.is_vessel]
    if not objects:
        names = ", ".join(i.name for i in scene.objects)
        raise InstructionError(f"instruction {instruction!r} names none of the scene's objects ({names})")
    return Goal(objects[0].id, vessels[0].id if vessels else "")


def counterfactuals(scene: Scene, goal: Goal, held: str = "") -> list[Goal]:
    """Other goals the scene affords at a decision point, each different from `goal`.

    With an object `held` (its id) only goals for that object remain (put it elsewhere, or just hold it);
    otherwise: the same object into every other vessel, every other object into the goal's vessel, and
    picking up every other object, in that order.
    """
    vessels = [v.id for v in scene.vessels]
    if held:
        return [g for g in (Goal(held), *(Goal(held, v) for v in vessels)) if g != goal]
    same_object = [Goal(goal.object, v) for v in vessels if v != goal.vessel]
    same_vessel = [Goal(o.id, goal.vessel) for o in scene.objects if o.id != goal.object] if goal.is_put else []
    picks = [Goal(o.id) for o in scene.objects if o.id != goal.object]
    return [*same_object, *same_vessel, *picks]
