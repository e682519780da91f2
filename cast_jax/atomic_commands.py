"""The six atomic navigation commands and the bands that define them.

One place for the command strings and the thresholds of the atomic decomposition (radians and
metres, REFERENCE section 3), so that the decomposition, the labelers and the atomic policy agree.
"""

from __future__ import annotations

import enum
import math


class AtomicCommand(enum.StrEnum):
    """An atomic navigation command; the value is the exact string used in prompts and data."""

    TURN_LEFT = "turn left"
    TURN_RIGHT = "turn right"
    ADJUST_LEFT = "adjust left"
    ADJUST_RIGHT = "adjust right"
    GO_FORWARD = "go forward"
    STOP = "stop"


ATOMIC_COMMANDS: tuple[str, ...] = tuple(c.value for c in AtomicCommand)

# A segment grows from index i while |yaw change| stays under TURN_YAW and it spans at most
# MAX_SEGMENT_STEPS steps (so at most MAX_SEGMENT_STEPS + 1 frames).
TURN_YAW: float = 0.9
MAX_SEGMENT_STEPS: int = 10
# |yaw change| below STRAIGHT_YAW counts as straight; ADJUST_YAW_MIN..ADJUST_YAW_MAX is an adjust.
STRAIGHT_YAW: float = 0.1
ADJUST_YAW_MIN: float = 0.1
ADJUST_YAW_MAX: float = 0.5
# Travel (metres) separating "go forward" from "stop".
STOP_DISTANCE: float = 0.5


def command_for_motion(yaw_change: float, distance: float) -> AtomicCommand | None:
    """Label one segment's net motion by the bands above; None where no band applies.

    Args:
        yaw_change: yaw[end] - yaw[start] in radians (wrapped here to [-pi, pi]).
        distance: straight-line travel |p[end] - p[start]| in metres.
    """
    dyaw = math.remainder(yaw_change, math.tau)
    if dyaw > TURN_YAW:
        return AtomicCommand.TURN_LEFT
    if dyaw < -TURN_YAW:
        return AtomicCommand.TURN_RIGHT
    if distance > STOP_DISTANCE and abs(dyaw) < STRAIGHT_YAW:
        return AtomicCommand.GO_FORWARD
    if distance < STOP_DISTANCE:
        return AtomicCommand.STOP
    if ADJUST_YAW_MIN <= abs(dyaw) <= ADJUST_YAW_MAX:
        return AtomicCommand.ADJUST_LEFT if dyaw > 0 else AtomicCommand.ADJUST_RIGHT
    return None
