"""Success detectors, pure functions of a scene and one arm state (see `cast_jax.tabletop.gripper`).

Following the paper's manipulation tasks: a pick task succeeds while the named object is held and
lifted; a put task succeeds once the object rests, released, on or in the named vessel.
"""

from __future__ import annotations

from cast_jax.tabletop.gripper import ArmState, footprint_contains
from cast_jax.tabletop.scene import Scene

LIFT_HEIGHT = 0.04  # metres between the table and a lifted object's bottom
REST_TOLERANCE = 1e-6  # metres: how close to the vessel's floor counts as resting on it


def picked_up(scene: Scene, state: ArmState, object_id: str) -> bool:
    """The object is in the closed gripper and its bottom is at least LIFT_HEIGHT above the table."""
    index = scene.index(object_id)
    return bool(state.held == index and not state.is_open and state.positions[index, 2] >= LIFT_HEIGHT)


def placed(scene: Scene, state: ArmState, object_id: str, vessel_id: str) -> bool:
    """The object is not held, its centre lies over the vessel's footprint and it rests on its floor."""
    index, vessel = scene.index(object_id), scene.index(vessel_id)
    if state.held == index or not scene.items[vessel].is_vessel:
        return False
    position, base = state.positions[index], state.positions[vessel]
    floor = base[2] + scene.items[vessel].spec.floor
    over = footprint_contains(scene.items[vessel], base[:2], position[:2])
    return bool(over and abs(position[2] - floor) <= REST_TOLERANCE)
