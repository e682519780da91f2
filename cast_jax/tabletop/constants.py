"""Fixed conventions of the tabletop world: frames, units, control rate and the Bridge action layout.

Frame: the robot's base at the origin, x forward (away from the robot, towards the far edge of the table),
y to the robot's left, z up; the table top is z = 0. Lengths are metres, angles radians.

Actions follow Bridge (WidowX, Open X-Embodiment `bridge_dataset`): 7 numbers per control step,
(dx, dy, dz, droll, dpitch, dyaw, gripper), the first six end-effector deltas per step in the base frame,
the last the gripper command, 1 = open and 0 = closed. The state is the end-effector pose and the
gripper's opening, (x, y, z, roll, pitch, yaw, gripper).
"""

from __future__ import annotations

import numpy as np

CONTROL_RATE: float = 5.0  # Hz: frames, states and policy calls (Bridge's WidowX rate).
ACTION_DIM: int = 7
STATE_DIM: int = 7

MAX_TRANSLATION: float = 0.03  # metres per step along the delta's direction (0.15 m/s).
MAX_ROTATION: float = 0.2  # radians per step, per axis.
GRIPPER_OPEN: float = 1.0
GRIPPER_CLOSED: float = 0.0
GRIPPER_THRESHOLD: float = 0.5  # a command below this closes the gripper.

# The end effector's reachable box (its fingertip centre) and the orientation limits.
WORKSPACE_LOW: np.ndarray = np.array([0.18, -0.28, 0.0])
WORKSPACE_HIGH: np.ndarray = np.array([0.62, 0.28, 0.30])
TILT_LIMIT: float = 0.5  # |roll|, |pitch| at most this

# The table top and the area where items are placed.
TABLE_LOW: tuple[float, float] = (0.12, -0.34)
TABLE_HIGH: tuple[float, float] = (0.68, 0.34)
PLACEMENT_LOW: tuple[float, float] = (0.23, -0.24)
PLACEMENT_HIGH: tuple[float, float] = (0.58, 0.24)

HOME: np.ndarray = np.array([0.30, 0.0, 0.18, 0.0, 0.0, 0.0])  # the usual start pose
IMAGE_SIZE: int = 128  # default square image side in pixels.
