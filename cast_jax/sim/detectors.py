"""Programmatic success detectors for the three task categories (pure functions of a rollout).

A rollout is the robot's positions at every control step, start included, and the id of what it
touched, if anything (a rollout ends at its first contact). Thresholds follow the paper: object
navigation ends within 0.5 m of the target and may touch it; referential and continuous tasks fail
on any collision; continuous tasks stay within 1 m of the structure for at least 2 m of travel.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from cast_jax.sim.world import World

REACH_DISTANCE = 0.5  # metres from the target's footprint
ALONG_DISTANCE = 1.0  # metres from the structure
ALONG_TRAVEL = 2.0  # metres of travel while near it
SIDE_MARGIN = 0.1  # metres beyond the target's extent, sideways
SIDE_DISTANCE = 1.5  # metres: "to the left of X" ends this close to X


@dataclasses.dataclass(frozen=True)
class Rollout:
    """What happened in one trial: positions (T, 2) at 4 Hz and the first element touched."""

    positions: np.ndarray
    collided_with: str | None = None

    def __post_init__(self) -> None:
        if self.positions.ndim != 2 or self.positions.shape[1] != 2 or not len(self.positions):
            raise ValueError(f"positions must have shape (T, 2), T >= 1; got {self.positions.shape}")


def reached(world: World, rollout: Rollout, target_id: str, *, allow_target_contact: bool) -> bool:
    """Object navigation (and "the door on the right"): end within 0.5 m of the target.

    Touching the target ends the rollout there; with `allow_target_contact` that counts as reaching
    it. Touching anything else fails.
    """
    if rollout.collided_with is not None and not (
        allow_target_contact and rollout.collided_with == target_id
    ):
        return False
    return bool(world.distance_to(target_id, rollout.positions[-1:])[0] <= REACH_DISTANCE)


def beside(world: World, rollout: Rollout, target_id: str, side: str) -> bool:
    """Referential: end on the `side` ("left"/"right") of the target, near it, without collision.

    Left and right are as seen from the start, looking at the target: the end's offset across the
    start-to-target line must exceed the target's extent by a margin, on the named side, and the
    end must lie within 1.5 m of the target's footprint.
    """
    if side not in ("left", "right"):
        raise ValueError(f"side must be 'left' or 'right', got {side!r}")
    if rollout.collided_with is not None:
        return False
    target = world.object(target_id)
    start, end = rollout.positions[0], rollout.positions[-1]
    forward = target.position - start
    forward /= max(np.linalg.norm(forward), 1e-9)
    left_normal = np.array([-forward[1], forward[0]])
    offset = float(left_normal @ (end - target.position)) * (1.0 if side == "left" else -1.0)
    near = world.distance_to(target_id, end[None])[0] <= SIDE_DISTANCE
    return bool(near and offset >= target.extent + SIDE_MARGIN)


def longest_run_near(distances: np.ndarray, positions: np.ndarray, within: float) -> float:
    """Longest travel (metres) over consecutive positions (T, 2) whose distances (T,) <= within."""
    inside = distances <= within
    step = np.linalg.norm(np.diff(positions, axis=0), axis=1)
    best = run = 0.0
    for i in range(1, len(positions)):
        run = run + step[i - 1] if inside[i] and inside[i - 1] else 0.0
        best = max(best, run)
    return best


def along(world: World, rollout: Rollout, structure_ids: tuple[str, ...]) -> bool:
    """Continuous: stay within 1 m of every named structure for >= 2 m of travel, no collision.

    With two structures ("between the couch and the tables") the robot must be near both at once.
    """
    if rollout.collided_with is not None:
        return False
    d = np.max([world.distance_to(s, rollout.positions) for s in structure_ids], axis=0)
    return longest_run_near(d, rollout.positions, ALONG_DISTANCE) >= ALONG_TRAVEL
