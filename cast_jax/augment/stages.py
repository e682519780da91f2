"""The row-producing stages of the augmentation pipeline, in order (REFERENCE sections 3-6).

Every stage reads the rows of the stages before it, makes one row per unit of work (keyed by the
trajectory id and indices, so a rerun finds it) and appends finished rows in batches to its `RowLog`.
A row records its outcome too (kept, or why it was rejected), so the report counts from rows alone.
VLM questions go through a `CachedBackend`: answers of an interrupted batch are in the answer store
and are not asked again.
"""

from __future__ import annotations

import dataclasses
import hashlib
from collections.abc import Iterable, Iterator, Sequence
from pathlib import Path
from typing import Any, TypeVar

import ml_collections
import numpy as np
from tqdm import tqdm

from cast_jax.atomic_commands import ATOMIC_COMMANDS, AtomicCommand, command_for_motion
from cast_jax.augment import prompts
from cast_jax.augment.actions import ActionSource
from cast_jax.augment.decompose import Segment, chunk_band, comparable_distance, decompose
from cast_jax.augment.ingest import BadInputTrajectory, Trajectory, read
from cast_jax.augment.rows import RowLog
from cast_jax.augment.vlm import CachedBackend, VLMRequest, label_correctness
from cast_jax.policies import chunk_to_poses

STAGES: tuple[str, ...] = ("ingest", "decompose", "describe", "summarize", "filter", "counterfactual", "actions")

T = TypeVar("T")


@dataclasses.dataclass
class Context:
    """What the stages share: the config, the output folder, the models and one row log per stage."""

    config: ml_collections.ConfigDict
    out: Path
    vlm: CachedBackend
    actions: ActionSource  # draws each counterfactual's chunk (stage 6)
    logs: dict[str, RowLog]
    trajectories: dict[str, Trajectory] = dataclasses.field(default_factory=dict)  # the readable ones
    segments: dict[str, list[Segment]] = dataclasses.field(default_factory=dict)

    def progress(self, items: Sequence[T], desc: str) -> Iterable[T]:
        return tqdm(items, desc=desc, disable=not self.config.progress, leave=False)


def derived_seed(*parts: object) -> int:
    """A 31-bit seed determined by `parts` alone (not by the order or batching of the rows)."""
    return int.from_bytes(hashlib.sha256("\0".join(map(str, parts)).encode()).digest()[:4], "big") >> 1


def batches(items: Sequence[T], size: int) -> Iterator[Sequence[T]]:
    for start in range(0, len(items), size):
        yield items[start: start + size]


def _ask(ctx: Context, stage: str, pending: Sequence[tuple[str, VLMRequest, dict[str, Any]]],
         finish: Any) -> None:
    """Asks the VLM for each (key, request, row so far) in batches; `finish(row, response)` completes a row.

    A request left unanswered (recorded in the answer store, counted in `ctx.vlm.failed`) makes no row, so
    the next run asks it again; the pipeline stops after the stage."""
    for batch in ctx.progress(list(batches(pending, ctx.config.vlm.batch_size)), stage):
        responses = ctx.vlm.answer_available([request for _, request, _ in batch])
        ctx.logs[stage].append([finish({"key": key, **row}, response)
                                for (key, _, row), response in zip(batch, responses, strict=True)
                                if response is not None])


# -- 1. ingest, 2. decompose --------------------------------------------------------------------


def ingest(ctx: Context, found: Sequence[tuple[str, Path]]) -> None:
    """Reads every trajectory; a bad one raises (on_bad=error) or is recorded as skipped (on_bad=skip)."""
    log = ctx.logs["ingest"]
    for traj_id, path in ctx.progress(found, "ingest"):
        row = log.get(traj_id)
        if row is not None and row["status"] == "bad":
            continue
        try:
            ctx.trajectories[traj_id] = read(traj_id, path)
        except BadInputTrajectory as e:
            if ctx.config.on_bad == "error":
                raise
            log.append([{"key": traj_id, "status": "bad", "reason": str(e), "frames": 0}])
            continue
        log.append([{"key": traj_id, "status": "ok", "reason": "", "frames": len(ctx.trajectories[traj_id])}])


def decompose_stage(ctx: Context) -> None:
    """Atomic segments of every trajectory (their starts are the decision points)."""
    log = ctx.logs["decompose"]
    for traj in ctx.trajectories.values():
        if traj.id not in log:
            segments = decompose(traj.positions, traj.yaws, waypoint_spacing=traj.spacing)
            log.append([{"key": traj.id, "segments": [[s.start, s.end, s.command.value] for s in segments]}])
        ctx.segments[traj.id] = [Segment(s, e, AtomicCommand(c)) for s, e, c in log.get(traj.id)["segments"]]


# -- 3. hindsight: describe, summarize ----------------------------------------------------------


def described_frames(ctx: Context, traj: Trajectory) -> range:
    """Frames t = K, 2K, ... < N; frame t is described from the pair (t - K, t)."""
    k = ctx.config.describe_every
    return range(k, len(traj), k)


def describe(ctx: Context) -> None:
    k = ctx.config.describe_every
    pending = [
        (key, prompts.describe_request(traj.image(t - k), traj.image(t), {"trajectory": traj.id, "frames": [t - k, t]}),
         {"trajectory": traj.id, "frame": t})
        for traj in ctx.trajectories.values() for t in described_frames(ctx, traj)
        if (key := f"{traj.id}:{t}") not in ctx.logs["describe"]
    ]
    _ask(ctx, "describe", pending,
         lambda row, response: {**row, "description": prompts.parse_describe(response.answer)})


def windows(ctx: Context, traj: Trajectory) -> list[tuple[int, int]]:
    """Seeded random windows of window_min..window_max consecutive described frames, as inclusive pose
    ranges (start, end): the window of described frames t_i..t_j covers poses t_i - K .. t_j."""
    described = described_frames(ctx, traj)
    c = ctx.config
    if len(described) < c.window_min:
        return []
    rng = np.random.default_rng(derived_seed(c.seed, "windows", traj.id))
    out: dict[tuple[int, int], None] = {}
    for _ in range(c.windows_per_trajectory):
        size = int(rng.integers(c.window_min, min(c.window_max, len(described)) + 1))
        first = int(rng.integers(0, len(described) - size + 1))
        out[described[first] - c.describe_every, described[first + size - 1]] = None
    return list(out)


def window_key(traj_id: str, start: int, end: int) -> str:
    return f"{traj_id}:{start}-{end}"


def summarize(ctx: Context) -> None:
    describe_log, k = ctx.logs["describe"], ctx.config.describe_every
    pending = []
    for traj in ctx.trajectories.values():
        for start, end in windows(ctx, traj):
            if (key := window_key(traj.id, start, end)) in ctx.logs["summarize"]:
                continue
            descriptions = [describe_log.get(f"{traj.id}:{t}")["description"] for t in range(start + k, end + 1, k)]
            ref = {"trajectory": traj.id, "start": start, "end": end}
            pending.append((key, prompts.summarize_request(descriptions, ref), ref))
    _ask(ctx, "summarize", pending, lambda row, response: {
        **row, "instructions": prompts.parse_summarize(response.answer),
        "correct": label_correctness(response, "instructions")})


# -- 4. filter ----------------------------------------------------------------------------------


def window_segments(ctx: Context, traj_id: str, start: int, end: int) -> list[Segment]:
    """Segments whose motion lies inside the window's poses start..end."""
    return [s for s in ctx.segments[traj_id] if s.start >= start and s.end <= end]


@dataclasses.dataclass(frozen=True)
class DecisionPoint:
    """A frame where counterfactual branches start: the command the robot executed from it, and the window's
    commands before it (the counterfactual prompt's history)."""

    frame: int
    executed: AtomicCommand
    before: tuple[AtomicCommand, ...]


def decision_points(ctx: Context, traj_id: str, start: int, end: int) -> list[DecisionPoint]:
    """The decision points of window start..end: every segment's start and, with `decision_stride` k > 0, every
    k-th frame after it inside the segment (at least 2 steps before its end).

    A frame inside a segment executes the rest of the segment's motion, labeled by the same bands
    (`command_for_motion`): odometry alone, so this holds for real data too. Segment starts alone leave the frames
    between them, e.g. all but the first of a long halt in front of an object, without any branch: there the data
    only ever shows the executed motion, whatever the instruction.
    """
    traj, stride = ctx.trajectories[traj_id], ctx.config.decision_stride
    points: list[DecisionPoint] = []
    before: list[AtomicCommand] = []
    for segment in window_segments(ctx, traj_id, start, end):
        points.append(DecisionPoint(segment.start, segment.command, tuple(before)))
        before.append(segment.command)
        for frame in range(segment.start + stride, segment.end - 1, stride) if stride > 0 else ():
            distance = float(np.hypot(*(traj.positions[segment.end] - traj.positions[frame])))
            command = command_for_motion(traj.yaws[segment.end] - traj.yaws[frame],
                                         comparable_distance(distance, traj.spacing))
            if command is not None:
                points.append(DecisionPoint(frame, command, tuple(before)))
    return points


def filter_stage(ctx: Context) -> None:
    """The VLM keeps the instructions that fit the window's atomic commands (or corrects them)."""
    log, pending = ctx.logs["filter"], []
    for row in ctx.logs["summarize"].rows():
        if row["key"] in log or row["trajectory"] not in ctx.trajectories:
            continue
        base = {k: row[k] for k in ("trajectory", "start", "end")}
        commands = [s.command for s in window_segments(ctx, row["trajectory"], row["start"], row["end"])]
        if not commands or not row["instructions"]:
            reason = "no_segments" if not commands else "no_instructions"
            log.append([{"key": row["key"], **base, "status": "dropped", "reason": reason, "kept": [],
                         "correct": None}])
            continue
        pending.append((row["key"], prompts.filter_request(row["instructions"], commands, base), base))

    def finish(row: dict[str, Any], response: Any) -> dict[str, Any]:
        result = prompts.parse_filter(response.answer)
        best, new = label_correctness(response, "best"), label_correctness(response, "new")
        correct = None if best is None or new is None else dict(zip(result.best + result.new, best + new, strict=True))
        kept = list(result.kept)
        return {**row, "status": "kept" if kept else "dropped", "reason": "" if kept else "none_kept", "kept": kept,
                "correct": None if correct is None else [correct[text] for text in kept]}

    _ask(ctx, "filter", pending, finish)


# -- 5. counterfactual instructions -------------------------------------------------------------


def counterfactual(ctx: Context) -> None:
    """Alternatives at every decision point (`decision_points`) of every kept window."""
    log, pending = ctx.logs["counterfactual"], []
    for row in ctx.logs["filter"].rows():
        if row["status"] != "kept" or row["trajectory"] not in ctx.trajectories:
            continue
        traj = ctx.trajectories[row["trajectory"]]
        for point in decision_points(ctx, traj.id, row["start"], row["end"]):
            key = f"{row['key']}:{point.frame}"
            if key in log:
                continue
            ref = {"trajectory": traj.id, "frame": point.frame}
            request = prompts.counterfactual_request(traj.image(point.frame), point.before, row["kept"],
                                                     point.executed, ref)
            pending.append((key, request, {"trajectory": traj.id, "window": [row["start"], row["end"]],
                                           "frame": point.frame, "executed": point.executed.value,
                                           "instructions": row["kept"]}))

    def finish(row: dict[str, Any], response: Any) -> dict[str, Any]:
        truth = label_correctness(response, "counterfactuals")
        pairs, rejected = [], {"executed": 0, "repeat": 0}
        seen = {row["executed"]}
        for i, item in enumerate(response.answer["counterfactuals"]):
            command = item["atomic_command"]
            if command in seen:
                rejected["executed" if command == row["executed"] else "repeat"] += 1
                continue
            seen.add(command)
            pairs.append({"index": i, "command": command, "instruction": item["instruction"].strip(),
                          "correct": None if truth is None else truth[i]})
        return {**row, "pairs": pairs, "rejected": rejected}

    _ask(ctx, "counterfactual", pending, finish)


# -- 6. counterfactual actions ------------------------------------------------------------------


def actions(ctx: Context) -> None:
    """The action source's chunk for each proposed command (`cast_jax.augment.actions`); a chunk outside the
    command's band is rejected ("outside_band"), as is a planner motion that would collide ("collision").

    Each (trajectory, frame, command) is drawn once, alone, with a seed derived from it, however many windows
    propose that command at that frame (overlapping windows share decision points): the same observation and
    command get the same chunk, and a rerun draws the same chunks.
    """
    log = ctx.logs["actions"]
    drawn = {(r["trajectory"], r["frame"], r["command"]): r for r in log.rows()}
    todo = [(f"{row['key']}:{pair['index']}", row, pair) for row in ctx.logs["counterfactual"].rows()
            if row["trajectory"] in ctx.trajectories for pair in row["pairs"]]
    todo = [item for item in todo if item[0] not in log]
    for key, row, pair in ctx.progress(todo, "actions"):
        traj, b = ctx.trajectories[row["trajectory"]], row["frame"]
        draw = (traj.id, b, pair["command"])
        if draw in drawn:
            outcome = {k: drawn[draw][k] for k in ("band", "status", "reason", "poses")}
        else:
            chunk = ctx.actions(traj, b, pair["command"], derived_seed(ctx.config.seed, "action", *draw))
            band = -1 if chunk is None else int(chunk_band(chunk, xp=np))
            kept = band == ATOMIC_COMMANDS.index(pair["command"])
            pose = np.array([*traj.positions[b], traj.yaws[b]])
            outcome = {"band": ATOMIC_COMMANDS[band] if band >= 0 else "", "status": "kept" if kept else "rejected",
                       "reason": "" if kept else ("collision" if chunk is None else "outside_band"),
                       "poses": chunk_to_poses(chunk, pose, traj.spacing).tolist() if kept else None}
        entry = {"key": key, "trajectory": traj.id, "window": row["window"], "frame": b, "index": pair["index"],
                 "command": pair["command"], "instruction": pair["instruction"], "correct": pair["correct"],
                 **outcome}
        drawn.setdefault(draw, entry)
        log.append([entry])
