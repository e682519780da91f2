"""The atomic decomposition heuristic and the chunk bands: pinned by properties and small worked examples."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cast_jax.atomic_commands import ATOMIC_COMMANDS, MAX_SEGMENT_STEPS, TURN_YAW, AtomicCommand, command_for_motion
from cast_jax.augment.decompose import (
    REFERENCE_SPACING,
    band_index,
    chunk_band,
    chunk_motion,
    comparable_distance,
    decompose,
)


def unicycle(turn_rates: np.ndarray, speeds: np.ndarray, yaw0: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Poses of a robot driving `speeds[i]` metres along heading yaw[i], then turning `turn_rates[i]`."""
    yaws = yaw0 + np.concatenate([[0.0], np.cumsum(turn_rates)])
    steps = np.stack([np.cos(yaws[:-1]), np.sin(yaws[:-1])], -1) * speeds[:, None]
    positions = np.concatenate([np.zeros((1, 2)), np.cumsum(steps, 0)])
    return positions, yaws


@st.composite
def trajectories(draw, max_len: int = 60):
    n = draw(st.integers(1, max_len))
    rates = draw(st.lists(st.floats(-0.6, 0.6), min_size=n, max_size=n))
    speeds = draw(st.lists(st.sampled_from([0.0, 0.02, 0.1, 0.2, 0.25, 0.3]), min_size=n, max_size=n))
    return unicycle(np.array(rates), np.array(speeds), draw(st.floats(-math.pi, math.pi)))


def wrap(a: float) -> float:
    return math.remainder(a, math.tau)


@settings(max_examples=200, deadline=None)
@given(trajectories(), st.sampled_from([None, 0.1, 0.2, 0.38]))
def test_segments_are_ordered_disjoint_and_short(traj, spacing):
    positions, yaws = traj
    segments = decompose(positions, yaws, waypoint_spacing=spacing)
    covered = np.zeros(len(yaws), int)
    for prev, seg in itertools.pairwise(segments):
        assert seg.start >= prev.end
    for seg in segments:
        assert 0 <= seg.start < seg.end < len(yaws)
        assert seg.steps <= MAX_SEGMENT_STEPS  # at most 11 poses
        covered[list(seg.frames)] += 1
    assert covered.max(initial=0) <= 1


@settings(max_examples=200, deadline=None)
@given(trajectories(), st.sampled_from([None, 0.1, 0.2, 0.38]))
def test_labels_match_their_bands_and_segments_are_maximal(traj, spacing):
    positions, yaws = traj
    for seg in decompose(positions, yaws, waypoint_spacing=spacing):
        dyaw = wrap(yaws[seg.end] - yaws[seg.start])
        distance = float(np.hypot(*(positions[seg.end] - positions[seg.start])))
        assert seg.command == command_for_motion(dyaw, comparable_distance(distance, spacing))
        # Grown as far as allowed: every inner pose is within the turn threshold of the start...
        assert all(abs(wrap(yaws[k] - yaws[seg.start])) < TURN_YAW for k in range(seg.start + 1, seg.end))
        # ...and growth stopped for a reason: a turn, the length limit or the end of the recording.
        assert abs(dyaw) >= TURN_YAW or seg.steps == MAX_SEGMENT_STEPS


@settings(max_examples=100, deadline=None)
@given(trajectories(), st.floats(0.05, 20.0), st.sampled_from([0.1, 0.2, 0.38]))
def test_thresholds_scale_with_waypoint_spacing(traj, scale, spacing):
    positions, yaws = traj
    assert decompose(positions * scale, yaws, waypoint_spacing=spacing * scale) == decompose(
        positions, yaws, waypoint_spacing=spacing
    )


@settings(max_examples=100, deadline=None)
@given(trajectories())
def test_step_units_at_the_reference_spacing_equal_metres(traj):
    positions, yaws = traj
    assert decompose(positions, yaws, waypoint_spacing=REFERENCE_SPACING) == decompose(positions, yaws)


@settings(max_examples=100, deadline=None)
@given(trajectories(), st.floats(-math.pi, math.pi), st.floats(-50, 50), st.floats(-50, 50))
def test_rigid_motions_do_not_change_segments(traj, angle, tx, ty):
    positions, yaws = traj
    c, s = math.cos(angle), math.sin(angle)
    moved = positions @ np.array([[c, s], [-s, c]]) + [tx, ty]
    assert decompose(moved, yaws + angle) == decompose(positions, yaws)


MIRROR = {
    AtomicCommand.TURN_LEFT: AtomicCommand.TURN_RIGHT,
    AtomicCommand.TURN_RIGHT: AtomicCommand.TURN_LEFT,
    AtomicCommand.ADJUST_LEFT: AtomicCommand.ADJUST_RIGHT,
    AtomicCommand.ADJUST_RIGHT: AtomicCommand.ADJUST_LEFT,
    AtomicCommand.GO_FORWARD: AtomicCommand.GO_FORWARD,
    AtomicCommand.STOP: AtomicCommand.STOP,
}


@settings(max_examples=100, deadline=None)
@given(trajectories())
def test_mirroring_swaps_left_and_right(traj):
    positions, yaws = traj
    original = decompose(positions, yaws)
    mirrored = decompose(positions * [1.0, -1.0], -yaws)
    assert [(s.start, s.end, MIRROR[s.command]) for s in original] == [(s.start, s.end, s.command) for s in mirrored]


def test_worked_examples():
    # Straight at 0.2 m/step: full-length go-forward segments sharing boundary poses; the tail is dropped.
    positions, yaws = unicycle(np.zeros(25), np.full(25, 0.2))
    segs = decompose(positions, yaws)
    assert [(s.start, s.end, s.command) for s in segs] == [(0, 10, "go forward"), (10, 20, "go forward")]
    # Standing still: stop.
    positions, yaws = unicycle(np.zeros(10), np.zeros(10))
    assert [(s.start, s.end, s.command) for s in decompose(positions, yaws)] == [(0, 10, "stop")]
    # A left arc of 0.35 rad/step: the yaw change passes 0.9 after 3 steps, so short turn-left segments.
    positions, yaws = unicycle(np.full(9, 0.35), np.full(9, 0.2))
    assert [(s.start, s.end, s.command) for s in decompose(positions, yaws)] == [
        (0, 3, "turn left"),
        (3, 6, "turn left"),
        (6, 9, "turn left"),
    ]
    # A gentle right drift over 10 steps (-0.3 rad in total) is an adjust.
    positions, yaws = unicycle(np.full(10, -0.03), np.full(10, 0.2))
    assert [s.command for s in decompose(positions, yaws)] == ["adjust right"]
    # Between straight and adjust (|dyaw| in (0.5, 0.9)) no band applies: dropped.
    positions, yaws = unicycle(np.full(10, 0.07), np.full(10, 0.2))
    assert decompose(positions, yaws) == []
    # Too short to move: nothing.
    assert decompose(np.zeros((1, 2)), np.zeros(1)) == []


def test_distance_in_steps_changes_labels_on_a_slow_dataset():
    # 0.04 m/step over 10 steps = 0.4 m: "stop" in metres, but 10 steps of motion at a 0.04 m spacing.
    positions, yaws = unicycle(np.zeros(10), np.full(10, 0.04))
    assert [s.command for s in decompose(positions, yaws)] == ["stop"]
    assert [s.command for s in decompose(positions, yaws, waypoint_spacing=0.04)] == ["go forward"]


def test_bad_inputs_raise():
    with pytest.raises(ValueError, match="positions must be"):
        decompose(np.zeros((5, 3)), np.zeros(5))
    with pytest.raises(ValueError, match="finite"):
        decompose(np.full((3, 2), np.nan), np.zeros(3))
    with pytest.raises(ValueError, match="waypoint_spacing"):
        decompose(np.zeros((3, 2)), np.zeros(3), waypoint_spacing=0.0)


@settings(max_examples=300, deadline=None)
@given(st.floats(-7, 7), st.floats(0, 3))
def test_band_index_is_command_for_motion(dyaw, distance):
    # Away from float32 rounding at the band edges the vectorized bands agree with the scalar definition.
    edges = [0.1, 0.5, 0.9]
    if any(abs(abs(wrap(dyaw)) - e) < 1e-5 for e in edges) or abs(distance - 0.5) < 1e-5:
        return
    expected = command_for_motion(dyaw, distance)
    got = int(band_index(np.float32(dyaw), np.float32(distance)))
    assert got == (-1 if expected is None else ATOMIC_COMMANDS.index(expected))


def test_chunk_motion_and_band():
    straight = np.tile([1.0, 0.0], (8, 1))
    heading, steps = chunk_motion(straight)
    assert float(heading) == pytest.approx(0.0) and float(steps) == pytest.approx(8.0)
    assert ATOMIC_COMMANDS[int(chunk_band(straight))] == "go forward"
    # An arc ending at +90 degrees: turn left; its mirror image turns right.
    angles = np.linspace(0, np.pi / 2, 8)
    arc = np.stack([np.cos(angles), np.sin(angles)], -1)
    assert float(chunk_motion(arc)[0]) == pytest.approx(np.pi / 2, abs=1e-5)
    bands = chunk_band(np.stack([arc, arc * [1, -1], np.zeros((8, 2))]))
    assert [ATOMIC_COMMANDS[int(b)] for b in bands] == ["turn left", "turn right", "stop"]
    # Centimetre jitter around a standstill is no heading: still "stop", not a turn.
    jitter = np.tile([0.0, -0.1], (8, 1))
    assert float(chunk_motion(jitter)[0]) == 0.0 and ATOMIC_COMMANDS[int(chunk_band(jitter))] == "stop"
    # Trailing standstill does not erase the heading: the last moving step defines it.
    parked = np.concatenate([arc[:5], np.zeros((3, 2))])
    assert float(chunk_motion(parked)[0]) == pytest.approx(angles[4], abs=1e-5)
