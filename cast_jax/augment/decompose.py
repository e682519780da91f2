"""Atomic decomposition: cut a trajectory into atomic segments from odometry alone.

The heuristic is the authors' (REFERENCE section 3) with the bands of `cast_jax.atomic_commands`; the
fixes are explicit:

* indices are unambiguous: a segment is the pose range `start..end` *inclusive*; its motion is measured
  from pose `start` to pose `end`, and the observation frames whose action belongs to it are
  `start..end-1` (`Segment.frames`). Consecutive segments share their boundary pose, so every step
  `i -> i+1` belongs to at most one segment and every frame starts at most one segment's motion;
* distances can be read in waypoint-spacing units (`waypoint_spacing=`), so one threshold means the same
  motion on datasets recorded at different speeds;
* a last segment cut short by the end of the recording (neither full length nor ended by a turn) is
  dropped rather than labeled by its truncation (it would mostly read as "stop").

`chunk_motion` and `band_index` apply the same bands to an action chunk (per-step deltas), so that
training-data filters and the command-following evaluation use the segment heuristic's definition.
"""

from __future__ import annotations

import dataclasses
import math
from types import ModuleType

import jax.numpy as jnp
import numpy as np

from cast_jax.atomic_commands import (
    ADJUST_YAW_MAX,
    ADJUST_YAW_MIN,
    ATOMIC_COMMANDS,
    MAX_SEGMENT_STEPS,
    STOP_DISTANCE,
    STRAIGHT_YAW,
    TURN_YAW,
    AtomicCommand,
    command_for_motion,
)

# The spacing (metres per step) at which the metric thresholds are read unchanged in step units: with
# `waypoint_spacing=s`, a distance d (metres) is compared as d * REFERENCE_SPACING / s, i.e. "stop" means
# less than STOP_DISTANCE / REFERENCE_SPACING = 2.5 waypoint steps. 0.2 m is the synthetic world's spacing.
REFERENCE_SPACING: float = 0.2


@dataclasses.dataclass(frozen=True)
class Segment:
    """An atomic segment: poses `start..end` (inclusive) of one trajectory, labeled `command`."""

    start: int
    end: int
    command: AtomicCommand

    @property
    def steps(self) -> int:
        return self.end - self.start

    @property
    def frames(self) -> range:
        """Observation frames whose next action belongs to this segment (the end pose starts the next one)."""
        return range(self.start, self.end)


def _wrap(angle: float) -> float:
    return math.remainder(angle, math.tau)


def comparable_distance(distance: float, waypoint_spacing: float | None) -> float:
    """A distance (metres) in the units the band thresholds are read in (see REFERENCE_SPACING)."""
    if waypoint_spacing is None:
        return distance
    if not waypoint_spacing > 0:
        raise ValueError(f"waypoint_spacing must be > 0, got {waypoint_spacing}")
    return distance * REFERENCE_SPACING / waypoint_spacing


def decompose(
    positions: np.ndarray,
    yaws: np.ndarray,
    *,
    waypoint_spacing: float | None = None,
    max_steps: int = MAX_SEGMENT_STEPS,
) -> list[Segment]:
    """Cuts one trajectory into labeled atomic segments, in order.

    A segment grows from pose i while the yaw change since i stays under TURN_YAW and it spans at most
    `max_steps` steps; it is labeled by `command_for_motion` on its net yaw change and distance. Segments
    no band applies to are dropped (a gap), as is a last segment truncated by the end of the recording.

    Args:
      positions: [N, 2] world positions (metres).
      yaws: [N] or [N, 1] headings (radians).
      waypoint_spacing: metres per step of this dataset; when given, distances are compared in step
        units (scaled so that REFERENCE_SPACING reads the metric thresholds unchanged). None: metres.
      max_steps: longest segment in steps (so at most max_steps + 1 poses).
    Returns: segments with 0 <= start < end < N, consecutive ones sharing at most a boundary pose.
    """
    positions = np.asarray(positions, np.float64)
    yaws = np.asarray(yaws, np.float64).reshape(-1)
    n = len(yaws)
    if positions.shape != (n, 2):
        raise ValueError(f"positions must be [N, 2] for N = {n} yaws, got {positions.shape}")
    if not (np.isfinite(positions).all() and np.isfinite(yaws).all()):
        raise ValueError("positions and yaws must be finite")
    if max_steps < 1:
        raise ValueError(f"max_steps must be >= 1, got {max_steps}")
    comparable_distance(0.0, waypoint_spacing)  # validates the spacing once

    segments = []
    start = 0
    while start < n - 1:
        end = start + 1
        while end < n - 1 and end - start < max_steps and abs(_wrap(yaws[end] - yaws[start])) < TURN_YAW:
            end += 1
        dyaw = _wrap(yaws[end] - yaws[start])
        truncated = end == n - 1 and end - start < max_steps and abs(dyaw) < TURN_YAW
        if not truncated:
            distance = float(np.hypot(*(positions[end] - positions[start])))
            command = command_for_motion(dyaw, comparable_distance(distance, waypoint_spacing))
            if command is not None:
                segments.append(Segment(start, end, command))
        start = end
    return segments


# Per-step deltas shorter than this (waypoint steps; 5 cm at 0.2 m) do not move a robot (the synthetic world's
# PD controller stops for nearer targets), so their direction is no heading: a "stop" chunk jittering by a
# centimetre sideways must not read as a turn.
MIN_HEADING_STEP: float = 0.25


def chunk_motion(
    chunk: jnp.ndarray, min_step: float = MIN_HEADING_STEP, xp: ModuleType = jnp
) -> tuple[jnp.ndarray, jnp.ndarray]:
    """Heading change and displacement of action chunks.

    Args:
      chunk: [..., H, 2] per-step deltas in the robot frame at the chunk's start, in waypoint-spacing units.
      min_step: deltas shorter than this (steps) carry no heading; the last longer one gives the heading.
      xp: the array module, jax.numpy (jittable) or numpy (inside tf.data, where jax would compile per shape).
    Returns: (heading change in radians, from the direction of travel at the end of the chunk; 0 if the
      chunk never moves), (straight-line displacement in waypoint steps), each [...].
    """
    chunk = xp.asarray(chunk, xp.float32)
    moving = xp.linalg.norm(chunk, axis=-1) > min_step  # [..., H]
    horizon = chunk.shape[-2]
    last = horizon - 1 - xp.argmax(moving[..., ::-1], axis=-1)  # index of the last moving step
    step = xp.take_along_axis(chunk, last[..., None, None], axis=-2)[..., 0, :]
    heading = xp.where(moving.any(-1), xp.arctan2(step[..., 1], step[..., 0]), 0.0)
    return heading, xp.linalg.norm(chunk.sum(-2), axis=-1)


def band_index(yaw_change: jnp.ndarray, distance: jnp.ndarray, xp: ModuleType = jnp) -> jnp.ndarray:
    """Vectorized `command_for_motion`: index into ATOMIC_COMMANDS, or -1 where no band applies.

    Args:
      yaw_change: [...] radians (wrapped here).
      distance: [...] in the thresholds' units (metres, or `comparable_distance` of metres).
      xp: the array module (see `chunk_motion`).
    """
    dyaw = xp.remainder(xp.asarray(yaw_change, xp.float32) + xp.pi, 2 * xp.pi) - xp.pi
    distance = xp.asarray(distance, xp.float32)
    index = {c: ATOMIC_COMMANDS.index(c) for c in AtomicCommand}
    adjust = (xp.abs(dyaw) >= ADJUST_YAW_MIN) & (xp.abs(dyaw) <= ADJUST_YAW_MAX)
    return xp.select(
        [
            dyaw > TURN_YAW,
            dyaw < -TURN_YAW,
            (distance > STOP_DISTANCE) & (jnp.abs(dyaw) < STRAIGHT_YAW),
            distance < STOP_DISTANCE,
            adjust & (dyaw > 0),
            adjust,
        ],
        [
            index[AtomicCommand.TURN_LEFT],
            index[AtomicCommand.TURN_RIGHT],
            index[AtomicCommand.GO_FORWARD],
            index[AtomicCommand.STOP],
            index[AtomicCommand.ADJUST_LEFT],
            index[AtomicCommand.ADJUST_RIGHT],
        ],
        default=-1,
    )


def chunk_band(chunk: jnp.ndarray, xp: ModuleType = jnp) -> jnp.ndarray:
    """[..., H, 2] per-step deltas (waypoint-spacing units) -> [...] command index of the chunk's motion, or -1.

    Distances are read in step units (REFERENCE_SPACING), as `decompose(..., waypoint_spacing=s)` does.
    """
    heading, steps = chunk_motion(chunk, xp=xp)
    return band_index(heading, steps * REFERENCE_SPACING, xp=xp)


def frame_labels(
    positions: np.ndarray, yaws: np.ndarray, targets: np.ndarray, *, waypoint_spacing: float | None
) -> np.ndarray:
    """The atomic command of every frame of one trajectory as a training sample: [N] int32 index into
    ATOMIC_COMMANDS, -1 for frames that are no sample.

    Frame t is a sample of segment s (from `decompose`) when t is one of s.frames, its chunk (the *source
    trajectory's* next H steps, which may run past the segment's end) lies inside the recording, and the
    chunk's own band (`chunk_band`) is s's command: the chunk is what the policy will be asked to produce
    for that command. Unlike windows that must fit inside a segment, this gives a 3-step turn 3 samples.

    Args:
      positions: [N, 2] metres; yaws: [N] radians.
      targets: [N, H, 2] per-step deltas of every frame in waypoint-spacing units
        (cast_jax.data.trajectory.navigation_targets).
      waypoint_spacing: metres per step, for `decompose`'s distance thresholds.
    """
    n, horizon = targets.shape[:2]
    labels = np.full(n, -1, np.int32)
    for seg in decompose(positions, yaws, waypoint_spacing=waypoint_spacing):
        frames = np.arange(seg.start, min(seg.end, n - horizon))  # chunks must lie inside the recording
        labels[frames] = ATOMIC_COMMANDS.index(seg.command)
    sample = labels >= 0
    if sample.any():
        bands = chunk_band(targets[sample], xp=np)
        labels[np.flatnonzero(sample)[bands != labels[sample]]] = -1
    return labels
