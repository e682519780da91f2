"""Realistic labeling mistakes for the noisy oracle, as edits of a true instruction.

Kinds (the noisy oracle's metadata names them):
  colour   the colour of a referenced object or structure changed ("the blue bin" -> "the red bin"), or
           a wrong one added to a colourless reference ("the pillar" -> "the green pillar");
  object   a referenced object replaced by another object of the world (or a structure by another one);
  side     left and right swapped;
  motion   another motion (hindsight only, for instructions naming no object, colour or side);
  command  counterfactuals only: the instruction of another command (instruction and command disagree).
"""

from __future__ import annotations

import dataclasses
import re
from collections.abc import Callable, Collection, Mapping, Sequence

import numpy as np

from cast_jax.sim.world import COLOURS, SceneObject, Structure, World

HINDSIGHT_MISTAKES: tuple[str, ...] = ("colour", "object", "side", "motion")
COUNTERFACTUAL_MISTAKES: tuple[str, ...] = ("colour", "object", "side", "command")
MOTIONS: tuple[str, ...] = ("turn left", "turn right", "go straight ahead", "stay where you are")

_SIDE = re.compile(r"\b(left|right)\b")


def swap_sides(text: str) -> str:
    return _SIDE.sub(lambda m: "right" if m.group(1) == "left" else "left", text)


@dataclasses.dataclass(frozen=True)
class Mention:
    """`text[start:end]` names `element` (an object by its reference, a structure by its name)."""

    start: int
    end: int
    element: SceneObject | Structure


def mentions(text: str, world: World) -> list[Mention]:
    """The world's objects and structures that `text` names, left to right; longer names win overlaps."""
    names: list[tuple[str, SceneObject | Structure]] = [
        (ref, o) for o in world.objects if (ref := world.reference(o)) is not None
    ]
    names += [(s.name, s) for s in world.structures]
    taken = np.zeros(len(text), bool)
    found = []
    for name, element in sorted(names, key=lambda pair: -len(pair[0])):
        for m in re.finditer(rf"(?<!\w){re.escape(name)}(?!\w)", text):
            if not taken[m.start(): m.end()].any():
                taken[m.start(): m.end()] = True
                found.append(Mention(m.start(), m.end(), element))
    return sorted(found, key=lambda m: m.start)


def phrase_mistakes(text: str, world: World, exclude_objects: Collection[str] = ()) -> dict[str, list[str]]:
    """Wrong variants of `text` by kind (colour, object, side; kinds without any are left out).

    Args:
        exclude_objects: ids of objects never swapped in (those in view may make the variant true).
    """
    out: dict[str, list[str]] = {"colour": [], "object": [], "side": []}
    if _SIDE.search(text):
        out["side"].append(swap_sides(text))
    for m in mentions(text, world):
        def replace(phrase: str, m: Mention = m) -> str:
            return text[: m.start] + phrase + text[m.end:]

        element = m.element
        if isinstance(element, SceneObject):
            out["colour"] += [replace(f"the {c} {element.kind}") for c in COLOURS if c != element.colour]
            out["object"] += [replace(ref) for o in world.objects
                              if o.id != element.id and o.id not in exclude_objects
                              and (ref := world.reference(o)) is not None]
        else:
            words = element.name.split()
            for i, word in enumerate(words):
                if word in COLOURS:
                    out["colour"] += [replace(" ".join([*words[:i], c, *words[i + 1:]])) for c in COLOURS if c != word]
            out["object"] += [replace(s.name) for s in world.structures if s.id != element.id]
    return {kind: list(dict.fromkeys(t for t in texts if t != text)) for kind, texts in out.items()
            if any(t != text for t in texts)}


def pick(candidates: Mapping[str, Sequence[str]], rng: np.random.Generator,
         acceptable: Callable[[str], bool]) -> tuple[str, str] | None:
    """(kind, text): kinds in random order, each kind's texts in random order, the first acceptable one."""
    kinds = sorted(candidates)
    for k in rng.permutation(len(kinds)):
        texts = candidates[kinds[k]]
        for j in rng.permutation(len(texts)):
            if acceptable(texts[j]):
                return kinds[k], texts[j]
    return None
