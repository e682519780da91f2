"""Fixed conventions of the synthetic navigation world, shared with the data pipeline and trainer."""

from __future__ import annotations

import math

WORLD_KINDS: tuple[str, ...] = ("office", "kitchen", "park")
# GNM dataset folder name (the `<world>` level of `<out>/<world>/<traj>/`) per world kind.
DATASET_NAMES: dict[str, str] = {kind: f"sim_{kind}" for kind in WORLD_KINDS}

FRAME_RATE: float = 4.0  # Hz: frames, poses and policy calls.
WAYPOINT_SPACING: float = 0.2  # metres per step: action deltas are divided by this.
NOMINAL_SPEED: float = WAYPOINT_SPACING * FRAME_RATE  # 0.8 m/s.
ACTION_HORIZON: int = 8  # steps per action chunk.

ROBOT_RADIUS: float = 0.2  # metres; a Kobuki-sized disc.
CAMERA_HEIGHT: float = 0.4  # metres above the floor.
CAMERA_FOV: float = math.radians(90.0)  # horizontal field of view.
IMAGE_SIZE: int = 128  # default square image side in pixels.


def dataset_name(kind: str) -> str:
    """The GNM dataset folder name of a world kind, e.g. "office" -> "sim_office"."""
    check_world_kind(kind)
    return DATASET_NAMES[kind]


def check_world_kind(kind: str) -> None:
    """Raise a ValueError naming the valid kinds if `kind` is not one of them."""
    if kind not in WORLD_KINDS:
        raise ValueError(f"unknown world kind {kind!r}; expected one of {', '.join(WORLD_KINDS)}")
