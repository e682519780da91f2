"""Benchmark reports: the success table (text / Markdown) and per-task maps with rollouts."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from cast_jax.sim.tasks import BenchmarkTask
from cast_jax.sim.trial import Trial
from cast_jax.sim.world import COLOURS, MATERIALS, World


def markdown_table(results: dict) -> str:
    """Per-task, per-category and overall success as a Markdown document."""
    lines = [
        f"# Steerability benchmark: {results['policy']}",
        "",
        f"seed {results['seed']}, {results['trials_per_task']} trials per task",
        "",
        "| task | category | instruction | success |",
        "|---|---|---|---|",
    ]
    for name, r in results["tasks"].items():
        lines.append(f"| {name} | {r['category']} | \"{r['instruction']}\" | "
                     f"{r['successes']}/{r['trials']} |")
    lines += ["", "| category | success | rate |", "|---|---|---|"]
    for cat, r in {**results["categories"], "overall": results["overall"]}.items():
        lines.append(f"| {cat} | {r['successes']}/{r['trials']} | {100 * r['success_rate']:.0f}% |")
    return "\n".join(lines) + "\n"


def text_table(results: dict) -> str:
    """The same table for a terminal."""
    rows = [f"{'task':<30} {'category':<12} {'success':>8}  instruction"]
    for name, r in results["tasks"].items():
        rows.append(f"{name:<30} {r['category']:<12} {r['successes']:>4}/{r['trials']:<3}  "
                    f"{r['instruction']}")
    rows.append("")
    for cat, r in {**results["categories"], "overall": results["overall"]}.items():
        rows.append(f"{cat:<30} {'':<12} {r['successes']:>4}/{r['trials']:<3}  "
                    f"{100 * r['success_rate']:.0f}%")
    return "\n".join(rows)


def draw_world(ax, world: World, highlight: Sequence[str] = ()) -> None:
    """Walls, objects (in their colours) and highlighted elements on a matplotlib axis."""
    from matplotlib import patches

    highlight = set(highlight)
    members = {m for s in world.structures if s.id in highlight for m in s.members}
    for w in world.walls:
        colour = np.array(MATERIALS[w.material][0]) / 255
        width = 4.0 if w.id in members else 2.0
        ax.plot([w.start[0], w.end[0]], [w.start[1], w.end[1]], color=colour, lw=width,
                solid_capstyle="butt", zorder=2)
    for o in world.objects:
        face = np.array(COLOURS[o.colour]) / 255
        edge, lw = ("black", 2.0) if o.id in highlight | members else ("dimgray", 0.5)
        if o.shape == "circle":
            patch = patches.Circle((o.x, o.y), o.size[0], fc=face, ec=edge, lw=lw, zorder=3)
        else:
            hx, hy = o.size
            corner = np.array([o.x, o.y]) - np.array(
                [hx * np.cos(o.yaw) - hy * np.sin(o.yaw), hx * np.sin(o.yaw) + hy * np.cos(o.yaw)])
            patch = patches.Rectangle(corner, 2 * hx, 2 * hy, angle=np.degrees(o.yaw), fc=face,
                                      ec=edge, lw=lw, zorder=3)
        ax.add_patch(patch)
    for s in world.structures:
        if s.id in highlight:
            guide = np.array(s.guide)
            ax.plot(guide[:, 0], guide[:, 1], ":", color="black", lw=1.0, zorder=2)
    xmin, ymin, xmax, ymax = world.bounds
    ax.set_xlim(xmin - 0.5, xmax + 0.5)
    ax.set_ylim(ymin - 0.5, ymax + 0.5)
    ax.set_aspect("equal")
    ax.set_facecolor((0.82, 0.82, 0.8))


def draw_task_map(task: BenchmarkTask, trials: Sequence[Trial], path: Path) -> None:
    """A PNG of the task's world with every trial's path: green succeeded, red failed."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import pyplot as plt

    path.parent.mkdir(parents=True, exist_ok=True)
    world = task.world
    xmin, ymin, xmax, ymax = world.bounds
    fig, ax = plt.subplots(figsize=(6.0, 6.0 * (ymax - ymin + 1) / (xmax - xmin + 1) + 0.6))
    draw_world(ax, world, highlight=[task.rule.target, *task.rule.structures])
    for trial in trials:
        colour = "tab:green" if trial.success else "tab:red"
        ax.plot(trial.poses[:, 0], trial.poses[:, 1], color=colour, lw=1.2, zorder=4)
        ax.plot(*trial.poses[0, :2], "o", color=colour, ms=3, zorder=5)
        ax.plot(*trial.poses[-1, :2], "x" if trial.collided_with else "s", color=colour, ms=5,
                zorder=5)
    wins = sum(t.success for t in trials)
    ax.set_title(f"{task.name}: \"{task.instruction}\"  {wins}/{len(trials)}", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)
