"""Referring expressions: every noun phrase that picks out exactly one object, as a person would say it.

`World.reference` gives the shortest phrase from the object alone ("the pillar", "the red chair") and
nothing where colour and kind tie (two green trees). People also point objects out by a landmark ("the
table next to the pillar") or from where they stand ("the far tree", "the door on the right"); a labeler
that never says so leaves such instructions out of the training data whatever the robot did. Each phrase
here is checked to fit one object only, so labels built from them stay correct by construction.
"""

from __future__ import annotations

import numpy as np

from cast_jax.sim import geometry
from cast_jax.sim.world import SceneObject, Structure, World

NEXT_TO = 2.2  # metres between centres: "the X next to the Y"
FAR_RATIO = 1.5  # "the far X": at least this many times as far as the other X ...
FAR_GAP = 2.0  # ... and this many metres farther
SIDE_BEARING = 0.3  # radians: "the X on the left" lies at least this far off the heading, the other X across it


def landmark_reference(world: World, obj: SceneObject) -> str | None:
    """"the table next to the pillar": the nearest object of a kind that occurs once, within NEXT_TO of `obj`,
    where no other object of `obj`'s kind is that near it; else None."""
    others = [o for o in world.objects_of_kind(obj.kind) if o.id != obj.id]
    if not others:
        return None  # "the pillar" already says it
    landmarks = [o for o in world.objects if o.kind != obj.kind and len(world.objects_of_kind(o.kind)) == 1
                 and np.linalg.norm(o.position - obj.position) <= NEXT_TO]
    if not landmarks:
        return None
    landmark = min(landmarks, key=lambda o: float(np.linalg.norm(o.position - obj.position)))
    if any(np.linalg.norm(o.position - landmark.position) <= NEXT_TO for o in others):
        return None
    return f"the {obj.kind} next to the {landmark.kind}"


def viewpoint_references(world: World, obj: SceneObject, pose: np.ndarray) -> list[str]:
    """"the far tree", "the near tree", "the door on the right": phrases that hold from `pose` (x, y, yaw)
    where `obj` has exactly one other object of its kind, clearly nearer or farther, or across the heading."""
    others = [o for o in world.objects_of_kind(obj.kind) if o.id != obj.id]
    if len(others) != 1:
        return []
    other = others[0]
    here = np.asarray(pose, np.float64)[:2]
    d_obj, d_other = (float(np.linalg.norm(o.position - here)) for o in (obj, other))
    phrases = []
    if d_obj >= FAR_RATIO * d_other and d_obj - d_other >= FAR_GAP:
        phrases.append(f"the far {obj.kind}")
    elif d_other >= FAR_RATIO * d_obj and d_other - d_obj >= FAR_GAP:
        phrases.append(f"the near {obj.kind}")
    b_obj, b_other = _bearing(obj, pose), _bearing(other, pose)
    if (abs(b_obj) < np.pi / 2 and abs(b_other) < np.pi / 2 and min(abs(b_obj), abs(b_other)) >= SIDE_BEARING
            and b_obj * b_other < 0):
        phrases.append(f"the {obj.kind} on the {'left' if b_obj > 0 else 'right'}")
    return phrases


def _bearing(obj: SceneObject, pose: np.ndarray) -> float:
    """Bearing (radians, > 0 left) of `obj`'s centre from `pose`."""
    local = geometry.to_robot_frame(obj.position, pose)
    return float(np.arctan2(local[1], local[0]))


def object_references(world: World, obj: SceneObject, pose: np.ndarray) -> list[str]:
    """Every phrase for `obj` seen from `pose`, the shortest (`World.reference`) first; [] if none fits."""
    phrases = [world.reference(obj), landmark_reference(world, obj), *viewpoint_references(world, obj, pose)]
    return list(dict.fromkeys(p for p in phrases if p is not None))


def structure_names(world: World, structure: Structure, lateral: float) -> list[str]:
    """What to call a followed structure: "the glass wall on the left" for walls (`lateral` > 0: the structure
    is on the robot's left), and the bare "the windows" too where no other structure shares its name."""
    name = structure.name.split(" on the ")[0]
    walls = not structure.members or any(m.startswith("wall") for m in structure.members)  # corridors too
    if name.startswith("rows of") or not walls:
        return [f"the {name}"]
    sided = f"the {name} on the {'left' if lateral > 0 else 'right'}"
    unique = sum(s.name.split(" on the ")[0] == name for s in world.structures) == 1
    return [sided, f"the {name}"] if unique else [sided]
