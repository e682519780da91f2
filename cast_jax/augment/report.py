"""Stage 8: ``<out>/report.json`` and ``<out>/report.md``, counted from the stage rows alone.

Per stage: rows in, kept, rejected by reason; atomic-command histograms of the original segments and
of the augmented data; label accuracy where the backend records correctness (oracles).
"""

from __future__ import annotations

import collections
import json
from pathlib import Path
from typing import Any

from cast_jax.atomic_commands import ATOMIC_COMMANDS
from cast_jax.augment.stages import Context


def _histogram(commands: list[str]) -> dict[str, int]:
    counts = collections.Counter(commands)
    return {c: counts.get(c, 0) for c in ATOMIC_COMMANDS}


def _accuracy(flags: list[bool | None]) -> dict[str, Any] | None:
    """Share of correct labels; None when there are none or the backend did not say."""
    if not flags or any(f is None for f in flags):
        return None
    return {"labels": len(flags), "correct": sum(flags), "accuracy": round(sum(flags) / len(flags), 4)}


def _flags(rows: list[dict[str, Any]]) -> list[bool | None]:
    """Per label of the rows' "correct" lists; one None for a row whose backend recorded none."""
    return [c for r in rows for c in (r["correct"] if r["correct"] is not None else [None])]


def build(ctx: Context, episodes: dict[str, int]) -> dict[str, Any]:
    logs = ctx.logs
    ingest = list(logs["ingest"].rows())
    segments = [s.command.value for segs in ctx.segments.values() for s in segs]
    summarize = list(logs["summarize"].rows())
    filtered = list(logs["filter"].rows())
    counterfactual = list(logs["counterfactual"].rows())
    actions = list(logs["actions"].rows())
    kept_actions = [r for r in actions if r["status"] == "kept"]
    stages = {
        "ingest": {"in": len(ingest), "kept": sum(r["status"] == "ok" for r in ingest),
                   "rejected": {"bad_trajectory": sum(r["status"] == "bad" for r in ingest)}},
        "decompose": {"trajectories": len(ctx.segments), "segments": len(segments)},
        "describe": {"frames": len(logs["describe"])},
        "summarize": {"windows": len(summarize), "instructions": sum(len(r["instructions"]) for r in summarize),
                      "trajectories_without_window": sum(
                          not any(r["trajectory"] == t for r in summarize) for t in ctx.trajectories)},
        "filter": {"in": len(filtered), "kept": sum(r["status"] == "kept" for r in filtered),
                   "rejected": dict(collections.Counter(r["reason"] for r in filtered if r["status"] != "kept")),
                   "instructions_kept": sum(len(r["kept"]) for r in filtered)},
        "counterfactual": {"decision_points": len(counterfactual),
                           "pairs_kept": sum(len(r["pairs"]) for r in counterfactual),
                           "rejected": {reason: sum(r["rejected"][reason] for r in counterfactual)
                                        for reason in ("executed", "repeat")}},
        "actions": {"in": len(actions), "kept": len(kept_actions),
                    "rejected": {"outside_band": len(actions) - len(kept_actions)}},
    }
    return {
        "stages": stages,
        "episodes": episodes,
        "histograms": {
            "original_segments": _histogram(segments),
            "counterfactual_proposed": _histogram([r["command"] for r in actions]),
            "counterfactual_episodes": _histogram([r["command"] for r in kept_actions]),
            "augmented_episodes": _histogram(segments + [r["command"] for r in kept_actions]),
        },
        "label_accuracy": {
            "summarize": _accuracy(_flags(summarize)),
            "filter": _accuracy(_flags([r for r in filtered if r["status"] == "kept"])),
            "counterfactual_pairs": _accuracy([p["correct"] for r in counterfactual for p in r["pairs"]]),
            "counterfactual_episodes": _accuracy([r["correct"] for r in kept_actions]),
        },
    }


def markdown(report: dict[str, Any]) -> str:
    lines = ["# CAST augmentation report", "", "## Stages", ""]
    for stage, counts in report["stages"].items():
        lines.append(f"- **{stage}**: " + ", ".join(f"{k} {v}" for k, v in counts.items()))
    lines += ["", "## Episodes", ""] + [f"- {k}: {v}" for k, v in report["episodes"].items()]
    lines += ["", "## Atomic commands", "", "| command | " + " | ".join(report["histograms"]) + " |",
              "|---|" + "---|" * len(report["histograms"])]
    for command in ATOMIC_COMMANDS:
        lines.append(f"| {command} | " + " | ".join(str(h[command]) for h in report["histograms"].values()) + " |")
    lines += ["", "## Label accuracy", ""]
    for what, acc in report["label_accuracy"].items():
        lines.append(f"- {what}: " + ("not recorded by the backend" if acc is None else
                                      f"{acc['correct']}/{acc['labels']} = {acc['accuracy']:.1%}"))
    return "\n".join(lines) + "\n"


def write(ctx: Context, episodes: dict[str, int]) -> dict[str, Any]:
    report = build(ctx, episodes)
    for name, text in (("report.json", json.dumps(report, indent=2) + "\n"), ("report.md", markdown(report))):
        path: Path = ctx.out / name
        tmp = path.with_suffix(".tmp")
        tmp.write_text(text)
        tmp.replace(path)
    return report
