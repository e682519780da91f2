"""The arm's state and its one step under a 7-D Bridge delta action, with the grasp rules.

Rules, applied in this order every step:
  1. The action is clipped: the translation to MAX_TRANSLATION along its own direction, each rotation
     to MAX_ROTATION; the new pose to the workspace (fingertips never below the table top).
  2. A gripper that closes (open before, command < 0.5 now) grasps the nearest object within reach:
     its footprint centre within GRASP_RADIUS of the fingertips' axis and the fingertips between the
     object's bottom and GRASP_TOP_MARGIN below its top. Closing on nothing grasps nothing.
  3. A held object is carried: it keeps its offset from the fingertips.
  4. A gripper that opens releases what it holds: the object drops straight down onto the vessel whose
     footprint holds its centre (resting on the vessel's floor), else onto the table.
Rotations turn the gripper but not what it holds (every item is upright and symmetric enough).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from cast_jax.tabletop.constants import (
    GRIPPER_CLOSED,
    GRIPPER_OPEN,
    GRIPPER_THRESHOLD,
    HOME,
    MAX_ROTATION,
    MAX_TRANSLATION,
    TABLE_HIGH,
    TABLE_LOW,
    TILT_LIMIT,
    WORKSPACE_HIGH,
    WORKSPACE_LOW,
)
from cast_jax.tabletop.scene import Item, Scene

GRASP_RADIUS = 0.02  # metres between the fingertips' axis and an object's centre
GRASP_TOP_MARGIN = 0.01  # metres: fingertips must be at least this far below the object's top
NOT_HELD = -1


@dataclasses.dataclass(frozen=True, eq=False)
class ArmState:
    """Everything that moves: the end effector, the gripper and where every item is.

    pose: (6,) fingertip centre x, y, z and roll, pitch, yaw. gripper: 1 open, 0 closed.
    positions: (N, 3) every item's footprint centre and bottom height, in scene order.
    held: index of the held object, or NOT_HELD. grasp_offset: (3,) held object minus fingertips.
    """

    pose: np.ndarray
    gripper: float
    positions: np.ndarray
    held: int = NOT_HELD
    grasp_offset: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(3))

    @property
    def is_open(self) -> bool:
        return self.gripper >= GRIPPER_THRESHOLD

    def vector(self) -> np.ndarray:
        """The Bridge-layout state (7,) float32: pose then gripper opening."""
        return np.append(self.pose, self.gripper).astype(np.float32)


def initial_state(scene: Scene, pose: np.ndarray | None = None) -> ArmState:
    """The scene's items where they start, an open gripper at `pose` (6,) (default HOME)."""
    pose = HOME if pose is None else np.asarray(pose, dtype=np.float64)
    return ArmState(clip_pose(pose), GRIPPER_OPEN, scene.start_positions())


def clip_action(action: np.ndarray) -> np.ndarray:
    """A (7,) action within the limits: translation norm, per-axis rotation, gripper in [0, 1]."""
    action = np.asarray(action, dtype=np.float64).reshape(-1)
    if action.shape != (7,) or not np.isfinite(action).all():
        raise ValueError(f"an action is 7 finite numbers (dx, dy, dz, droll, dpitch, dyaw, gripper), got {action}")
    move = action[:3]
    norm = np.linalg.norm(move)
    if norm > MAX_TRANSLATION:
        move = move * (MAX_TRANSLATION / norm)
    return np.concatenate([move, np.clip(action[3:6], -MAX_ROTATION, MAX_ROTATION),
                           [np.clip(action[6], 0.0, 1.0)]])


def clip_pose(pose: np.ndarray) -> np.ndarray:
    """(6,) pose inside the workspace, tilt within its limit, yaw wrapped to [-pi, pi)."""
    xyz = np.clip(pose[:3], WORKSPACE_LOW, WORKSPACE_HIGH)
    tilt = np.clip(pose[3:5], -TILT_LIMIT, TILT_LIMIT)
    yaw = (pose[5] + np.pi) % (2 * np.pi) - np.pi
    return np.concatenate([xyz, tilt, [yaw]])


def grasp_candidate(scene: Scene, positions: np.ndarray, tip: np.ndarray) -> int:
    """Index of the nearest object the fingertips at `tip` (3,) can grasp, or NOT_HELD."""
    best, best_distance = NOT_HELD, np.inf
    for n, item in enumerate(scene.items):
        if item.is_vessel:
            continue
        offset = float(np.hypot(*(tip[:2] - positions[n, :2])))
        bottom = positions[n, 2]
        within_height = bottom <= tip[2] <= bottom + item.spec.height - GRASP_TOP_MARGIN
        if offset <= GRASP_RADIUS and within_height and offset < best_distance:
            best, best_distance = n, offset
    return best


def support_below(scene: Scene, positions: np.ndarray, point: np.ndarray) -> int:
    """Index of the vessel whose footprint holds `point` (2,), or NOT_HELD for the bare table."""
    for n, item in enumerate(scene.items):
        if item.is_vessel and footprint_contains(item, positions[n, :2], point):
            return n
    return NOT_HELD


def footprint_contains(item: Item, centre: np.ndarray, point: np.ndarray) -> bool:
    """Whether `point` (2,) lies inside `item`'s footprint centred at `centre` (2,)."""
    offset = np.abs(np.asarray(point, dtype=np.float64) - centre)
    if item.spec.shape == "box":
        return bool(np.all(offset <= np.array(item.spec.size)))
    return bool(np.hypot(*offset) <= item.spec.size[0])


def release(scene: Scene, positions: np.ndarray, index: int) -> np.ndarray:
    """Positions (N, 3) after object `index` drops from where it is onto a vessel or the table."""
    positions = positions.copy()
    xy = np.clip(positions[index, :2], TABLE_LOW, TABLE_HIGH)
    vessel = support_below(scene, positions, xy)
    floor = 0.0 if vessel == NOT_HELD else positions[vessel, 2] + scene.items[vessel].spec.floor
    positions[index] = [*xy, floor]
    return positions


def step(scene: Scene, state: ArmState, action: np.ndarray) -> ArmState:
    """The state after one control step of `action` (7,) (see the module docstring for the rules)."""
    action = clip_action(action)
    pose = clip_pose(state.pose + action[:6])
    closed = action[6] < GRIPPER_THRESHOLD
    positions, held, offset = state.positions, state.held, state.grasp_offset
    if closed and state.is_open and held == NOT_HELD:
        held = grasp_candidate(scene, positions, pose[:3])
        if held != NOT_HELD:
            offset = positions[held] - pose[:3]
    if held != NOT_HELD:
        positions = positions.copy()
        positions[held] = pose[:3] + offset
        positions[held, 2] = max(positions[held, 2], 0.0)  # pressed onto the table, not through it
        if not closed:
            positions, held, offset = release(scene, positions, held), NOT_HELD, np.zeros(3)
    return ArmState(pose, GRIPPER_CLOSED if closed else GRIPPER_OPEN, positions, held, offset)
