"""Pictures of counterfactual branches for the report: ``<out>/figures/branches_<i>.png``.

For the first `FIGURES` trajectories (in id order) with a decision point whose kept counterfactual
chunks have at least two different commands, one PNG of its first such point: the frame there, and a
top-down plot of the trajectory (the windows branching there in bold, the executed segment dashed), every
kept counterfactual chunk as world poses, coloured by command and labeled with its instruction, and the
scene's walls and objects where the trajectory folder has a ``scene.json`` (generated data).

Drawn on a bare `matplotlib.figure.Figure` (Agg, no pyplot state) and saved without a date or version in
the metadata, so a rerun writes the same bytes.
"""

from __future__ import annotations

import collections
import io
import os
import textwrap
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.figure import Figure
from PIL import Image

from cast_jax.atomic_commands import ATOMIC_COMMANDS, AtomicCommand
from cast_jax.augment.decompose import Segment
from cast_jax.augment.ingest import Trajectory
from cast_jax.sim.report import draw_world
from cast_jax.sim.scene import read_scene

FIGURES = 4  # decision points drawn
FIGURES_DIR = "figures"
COMMAND_COLOURS: dict[str, str] = dict(zip(ATOMIC_COMMANDS, ("tab:blue", "tab:red", "tab:cyan", "tab:orange",
                                                            "tab:green", "tab:purple"), strict=True))
MARGIN = 1.0  # metres of the scene shown around the branches ...
MIN_HALF_WIDTH = 3.0  # ... and at least this far around them (the chunks are a metre or two long)


def decision_points(kept_actions: Iterable[dict[str, Any]], count: int = FIGURES
                    ) -> list[tuple[str, int, list[dict[str, Any]]]]:
    """(trajectory, frame, its kept action rows) of the first decision point with two or more different
    commands in each of the first `count` trajectories that have one (one per trajectory: varied pictures).

    Overlapping windows share decision points and propose the same branch there again: a point's rows are one
    per (command, instruction), the first by key."""
    by_point: dict[tuple[str, int], list[dict[str, Any]]] = collections.defaultdict(list)
    for row in kept_actions:
        by_point[row["trajectory"], row["frame"]].append(row)
    chosen: dict[str, int] = {}
    for t, b in sorted(by_point):
        if t not in chosen and len({r["command"] for r in by_point[t, b]}) >= 2:
            chosen[t] = b
    def distinct(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
        first: dict[tuple[str, str], dict[str, Any]] = {}
        for row in sorted(rows, key=lambda r: r["key"]):
            first.setdefault((row["command"], row["instruction"]), row)
        return list(first.values())

    return [(t, b, distinct(by_point[t, b])) for t, b in list(chosen.items())[:count]]


def _view(ax: Any, paths: Sequence[np.ndarray]) -> None:
    """Square limits around every [n, 2] path plus MARGIN, at least MIN_HALF_WIDTH from the centre."""
    xy = np.concatenate(paths)
    centre = (xy.min(0) + xy.max(0)) / 2
    half = max((xy.max(0) - xy.min(0)).max() / 2 + MARGIN, MIN_HALF_WIDTH)
    ax.set_xlim(centre[0] - half, centre[0] + half)
    ax.set_ylim(centre[1] - half, centre[1] + half)
    ax.set_aspect("equal")


def draw(traj: Trajectory, segment: Segment, window: tuple[int, int], branches: Sequence[dict[str, Any]]) -> bytes:
    """The PNG of one decision point: `segment` is the executed motion starting there, `window` the frames
    (start, end), inclusive, drawn in bold; `branches` are kept action rows ("poses" [H+1, 3] world
    (x, y, yaw), "command", "instruction") branching from it."""
    b = segment.start
    fig = Figure(figsize=(9.0, 4.9), dpi=80)
    image_ax, map_ax = fig.subplots(1, 2, width_ratios=(1, 1.6))
    with Image.open(io.BytesIO(traj.image(b))) as img:
        image_ax.imshow(np.asarray(img.convert("RGB")), interpolation="nearest")
    image_ax.set_title(f"frame {b}", fontsize=9)
    image_ax.set_axis_off()

    scene = traj.path / "scene.json"
    if scene.is_file():
        draw_world(map_ax, read_scene(scene).world)
    start, end = window
    map_ax.plot(*traj.positions.T, color="0.55", lw=0.8, zorder=4, label="trajectory")
    map_ax.plot(*traj.positions[start: end + 1].T, color="black", lw=1.8, zorder=5, label=f"windows {start}-{end}")
    map_ax.plot(*traj.positions[start], "o", color="black", ms=5, zorder=5, label=f"window start (frame {start})")
    # Markers on every pose: a turn in place is a line of zero length.
    map_ax.plot(*traj.positions[b: segment.end + 1].T, "--", color=COMMAND_COLOURS[segment.command.value], lw=2.2,
                marker="o", ms=3, zorder=6, label=f"executed: {segment.command.value}")
    paths = [traj.positions[b: segment.end + 1]]
    labels: set[tuple[str, str]] = set()
    for row in branches:
        poses = np.asarray(row["poses"], np.float64)  # [H+1, 3]
        colour, label = COMMAND_COLOURS[row["command"]], (row["command"], row["instruction"])
        map_ax.plot(*poses[:, :2].T, color=colour, lw=1.6, marker=".", ms=3, zorder=7,
                    label=None if label in labels else textwrap.shorten(f"{label[0]}: \"{label[1]}\"", 70))
        labels.add(label)
        paths.append(poses[:, :2])
    x, y = traj.positions[b]
    map_ax.plot(x, y, "*", color="black", ms=11, zorder=8, label=f"decision point (frame {b})")
    map_ax.annotate("", (x + 0.6 * np.cos(traj.yaws[b]), y + 0.6 * np.sin(traj.yaws[b])), (x, y), zorder=8,
                    arrowprops={"arrowstyle": "->", "color": "black", "lw": 1.2})
    _view(map_ax, paths)
    map_ax.set_title(f"{traj.id}, decision point at frame {b}", fontsize=9)
    map_ax.tick_params(labelsize=7)
    fig.legend(*map_ax.get_legend_handles_labels(), loc="lower center", ncol=2, fontsize=7, frameon=False)
    fig.subplots_adjust(left=0.02, right=0.98, top=0.94, bottom=0.25, wspace=0.08)
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", metadata={"Software": None})  # no version: the same bytes on a rerun
    return buffer.getvalue()


def write(out: Path, trajectories: dict[str, Trajectory], segments: dict[str, list[Segment]],
          kept_actions: Iterable[dict[str, Any]], executed: dict[tuple[str, int], str]) -> list[dict[str, Any]]:
    """Writes the pictures under `out`/figures; returns one entry per picture (file relative to `out`).

    `executed`: the command executed from each decision point (trajectory, frame), as the counterfactual stage
    recorded it (a point inside a segment executes the rest of it)."""
    entries = []
    points = decision_points(r for r in kept_actions if r["trajectory"] in trajectories)
    if points:
        (out / FIGURES_DIR).mkdir(exist_ok=True)
    for i, (traj_id, b, rows) in enumerate(points, 1):
        containing = next(s for s in segments[traj_id] if s.start <= b < s.end)
        segment = Segment(b, containing.end, AtomicCommand(executed[traj_id, b]))
        window = min(r["window"][0] for r in rows), max(r["window"][1] for r in rows)  # the windows' union
        name = f"{FIGURES_DIR}/branches_{i}.png"
        tmp = out / f"{name}.tmp"
        tmp.write_bytes(draw(trajectories[traj_id], segment, window, rows))
        os.replace(tmp, out / name)
        entries.append({"file": name, "trajectory": traj_id, "frame": b, "executed": segment.command.value,
                        "branches": [{"command": r["command"], "instruction": r["instruction"]} for r in rows]})
    return entries
