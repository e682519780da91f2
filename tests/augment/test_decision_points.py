"""Decision points (where counterfactual branches start) and the counterfactual-actions stage's one draw per
(trajectory, frame, command): the segment starts by default, every k-th frame inside a segment with
`decision_stride=k`, read from odometry alone."""

from __future__ import annotations

from pathlib import Path

import hypothesis.strategies as st
import ml_collections
import numpy as np
import pytest
from hypothesis import given, settings

from cast_jax.atomic_commands import AtomicCommand, command_for_motion
from cast_jax.augment import pipeline, stages
from cast_jax.augment.decompose import Segment, comparable_distance, decompose
from cast_jax.augment.ingest import Trajectory, discover
from cast_jax.augment.rows import RowLog
from cast_jax.train.config_loading import config_from_args

SPACING = 0.2


def _trajectory(turn_rates: np.ndarray, speeds: np.ndarray) -> Trajectory:
    """A unicycle path from per-step turn (rad) and travel (m): poses [N + 1]."""
    yaws = np.concatenate([[0.0], np.cumsum(turn_rates)])
    steps = np.stack([np.cos(yaws[1:]), np.sin(yaws[1:])], axis=1) * speeds[:, None]
    positions = np.concatenate([np.zeros((1, 2)), np.cumsum(steps, axis=0)])
    frames = tuple(Path(f"{i}.jpg") for i in range(len(yaws)))
    return Trajectory("sim_test/t0", Path("."), "sim_test", SPACING, positions, yaws, frames)


def _context(traj: Trajectory, stride: int, tmp_path: Path | None = None) -> stages.Context:
    config = ml_collections.ConfigDict({"decision_stride": stride, "seed": 0, "progress": False})
    logs = {} if tmp_path is None else {s: RowLog(tmp_path / f"{s}.jsonl") for s in ("counterfactual", "actions")}
    ctx = stages.Context(config, Path("."), None, None, logs)  # type: ignore[arg-type]
    ctx.trajectories[traj.id] = traj
    ctx.segments[traj.id] = decompose(traj.positions, traj.yaws, waypoint_spacing=SPACING)
    return ctx


def _drive_halt_turn() -> Trajectory:
    """10 steps straight at 0.2 m, 10 standing, 10 turning left on an arc, 10 straight."""
    turns = np.concatenate([np.zeros(20), np.full(10, 0.12), np.zeros(10)])
    speeds = np.concatenate([np.full(10, 0.2), np.zeros(10), np.full(20, 0.15)])
    return _trajectory(turns, speeds)


def test_by_default_the_decision_points_are_the_segment_starts() -> None:
    traj = _drive_halt_turn()
    ctx = _context(traj, stride=0)
    points = stages.decision_points(ctx, traj.id, 0, len(traj) - 1)
    segments = ctx.segments[traj.id]
    assert [(p.frame, p.executed) for p in points] == [(s.start, s.command) for s in segments]
    assert [p.before for p in points] == [tuple(s.command for s in segments[:i]) for i in range(len(segments))]


def test_a_stride_adds_frames_inside_segments_labeled_by_the_rest_of_their_motion() -> None:
    traj = _drive_halt_turn()
    ctx = _context(traj, stride=3)
    points = stages.decision_points(ctx, traj.id, 0, len(traj) - 1)
    by_frame = {p.frame: p for p in points}
    stop = next(s for s in ctx.segments[traj.id] if s.command == AtomicCommand.STOP)
    # the halt (a whole segment of standing) now branches at its start and every third frame after it
    assert [f for f in by_frame if stop.start <= f < stop.end] == list(range(stop.start, stop.end - 1, 3))
    assert all(by_frame[f].executed == AtomicCommand.STOP for f in range(stop.start, stop.end - 1, 3))
    # an inner frame's history includes the segment it stands in (the robot has started executing it)
    inner = by_frame[stop.start + 3]
    assert inner.before[-1] == AtomicCommand.STOP


@settings(max_examples=40, deadline=None)
@given(st.lists(st.tuples(st.floats(-0.3, 0.3), st.floats(0.0, 0.25)), min_size=4, max_size=60),
       st.integers(1, 5))
def test_decision_points_follow_the_segments_for_any_path(steps: list[tuple[float, float]], stride: int) -> None:
    turns, speeds = (np.array(x) for x in zip(*steps, strict=True))
    traj = _trajectory(turns, speeds)
    starts = stages.decision_points(_context(traj, 0), traj.id, 0, len(traj) - 1)
    points = stages.decision_points(_context(traj, stride), traj.id, 0, len(traj) - 1)
    segments: list[Segment] = _context(traj, 0).segments[traj.id]
    frames = [p.frame for p in points]
    assert frames == sorted(set(frames))  # in order, each frame once
    assert {(p.frame, p.executed) for p in starts} <= {(p.frame, p.executed) for p in points}
    for p in points:
        segment = next(s for s in segments if s.start <= p.frame < s.end)
        offset = p.frame - segment.start
        assert offset % stride == 0 and (offset == 0 or p.frame < segment.end - 1)
        if offset:
            distance = float(np.hypot(*(traj.positions[segment.end] - traj.positions[p.frame])))
            assert p.executed == command_for_motion(traj.yaws[segment.end] - traj.yaws[p.frame],
                                                    comparable_distance(distance, SPACING))


def test_a_decision_window_keeps_only_its_own_segments() -> None:
    traj = _drive_halt_turn()
    ctx = _context(traj, stride=2)
    stop = next(s for s in ctx.segments[traj.id] if s.command == AtomicCommand.STOP)
    start, end = stop.start, stop.end  # the halt only
    points = stages.decision_points(ctx, traj.id, start, end)
    assert points and all(start <= p.frame < end for p in points)
    assert all(p.executed == AtomicCommand.STOP for p in points)


class _CountingSource:
    def __init__(self) -> None:
        self.calls: list[tuple[int, str, int]] = []

    def __call__(self, traj: Trajectory, frame: int, command: str, seed: int) -> np.ndarray:
        self.calls.append((frame, command, seed))
        rng = np.random.default_rng(seed)
        return np.tile([[1.0, 0.0]], (8, 1)) + rng.normal(0.0, 0.01, (8, 2))  # a go-forward chunk


def test_each_command_at_a_frame_is_drawn_once_however_many_windows_propose_it(tmp_path: Path) -> None:
    traj = _drive_halt_turn()
    ctx = _context(traj, stride=0, tmp_path=tmp_path)
    pair = {"index": 0, "command": "go forward", "instruction": "go straight ahead", "correct": True}
    rows = [{"key": f"{traj.id}:{w}:2", "trajectory": traj.id, "window": [w, 20], "frame": 2, "pairs": [pair]}
            for w in (0, 1)]
    ctx.logs["counterfactual"].append(rows)
    ctx.actions = source = _CountingSource()
    stages.actions(ctx)
    kept = list(ctx.logs["actions"].rows())
    assert len(source.calls) == 1 and len(kept) == 2
    assert kept[0]["poses"] == kept[1]["poses"] and kept[0]["status"] == "kept"
    assert [r["window"] for r in kept] == [[0, 20], [1, 20]]

    # a resumed run (a new window at the same frame) reuses the logged draw, and a new folder draws the same chunk
    ctx.logs["counterfactual"].append([{**rows[0], "key": f"{traj.id}:2:2", "window": [2, 20]}])
    stages.actions(ctx)
    assert len(source.calls) == 1 and len(ctx.logs["actions"]) == 3
    fresh = _context(traj, stride=0, tmp_path=tmp_path / "fresh")
    fresh.logs["counterfactual"].append(rows[:1])
    fresh.actions = again = _CountingSource()
    stages.actions(fresh)
    assert again.calls == source.calls
    assert next(fresh.logs["actions"].rows())["poses"] == kept[0]["poses"]


def test_the_manifest_records_a_stride_only_where_it_is_set(src: Path, tmp_path: Path) -> None:
    """Folders made before the field existed ran with segment starts only, and resume unchanged."""
    found = discover(src)
    default = config_from_args("augment:tiny", [("src", str(src)), ("out", str(tmp_path / "out"))])
    strided = config_from_args("augment:tiny", [("src", str(src)), ("out", str(tmp_path / "out")),
                                                ("decision_stride", "3")])
    assert "decision_stride" not in pipeline.manifest(default, src, found)["config"]
    assert pipeline.manifest(strided, src, found)["config"]["decision_stride"] == 3

    out = tmp_path / "out"
    out.mkdir()
    pipeline.write_json(out / pipeline.MANIFEST, pipeline.manifest(default, src, found))
    assert pipeline.check_output(out, pipeline.manifest(default, src, found))
    with pytest.raises(pipeline.OutputFolderError, match="decision_stride: None there, 3 now"):
        pipeline.check_output(out, pipeline.manifest(strided, src, found))


def test_a_negative_stride_is_a_config_error(src: Path, tmp_path: Path) -> None:
    from cast_jax.errors import ConfigError

    config = config_from_args("augment:tiny", [("src", str(src)), ("out", str(tmp_path)), ("decision_stride", "-1"),
                                               ("counterfactual_actions", "planner")])
    with pytest.raises(ConfigError, match="decision_stride"):
        pipeline.check_config(config)


def test_the_report_draws_a_decision_point_inside_a_segment(tmp_path: Path) -> None:
    from PIL import Image

    from cast_jax.augment import figures

    base = _drive_halt_turn()
    for i in range(len(base)):
        Image.new("RGB", (16, 16), (40, 90, 160)).save(tmp_path / f"{i}.jpg")
    traj = Trajectory(base.id, tmp_path, base.dataset, SPACING, base.positions, base.yaws,
                      tuple(tmp_path / f"{i}.jpg" for i in range(len(base))))
    ctx = _context(traj, stride=3)
    inner = next(p for p in stages.decision_points(ctx, traj.id, 0, len(traj) - 1)
                 if all(s.start != p.frame for s in ctx.segments[traj.id]))
    pose = [*traj.positions[inner.frame], traj.yaws[inner.frame]]
    rows = [{"key": f"k{i}", "trajectory": traj.id, "window": [0, 30], "frame": inner.frame, "command": command,
             "instruction": command, "poses": [pose] * 9} for i, command in enumerate(("turn left", "turn right"))]
    entries = figures.write(tmp_path, {traj.id: traj}, ctx.segments, rows,
                            {(traj.id, inner.frame): inner.executed.value})
    assert [(e["frame"], e["executed"]) for e in entries] == [(inner.frame, inner.executed.value)]
    assert (tmp_path / entries[0]["file"]).read_bytes().startswith(b"\x89PNG")
