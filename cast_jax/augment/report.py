"""Stage 8: ``<out>/report.json``, ``<out>/report.md`` and ``<out>/figures/*.png``, from the stage rows alone.

Per stage: rows in, kept, rejected by reason; atomic-command histograms of the original segments and
of the augmented data; label accuracy where the backend records correctness (oracles); the paper's bound
H(l^a | o) - H(l^a | l, o) before and after augmentation (cast_jax.augment.information); pictures of a
few decision points with their counterfactual branches (cast_jax.augment.figures).
"""

from __future__ import annotations

import collections
import json
from pathlib import Path
from typing import Any

from cast_jax.atomic_commands import ATOMIC_COMMANDS
from cast_jax.augment import figures
from cast_jax.augment.information import Sample, bound, episode_samples
from cast_jax.augment.stages import Context, decision_points
from cast_jax.augment.vlm import STAGES as VLM_STAGES
from cast_jax.augment.write import counterfactual_start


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


def _samples(ctx: Context) -> dict[str, list[Sample]]:
    """Samples at decision points: "before", the hindsight windows; "after", those plus the counterfactual
    and atomic episodes that the write stage makes (an episode acts at every decision point it observes: a
    counterfactual's prefix carries the executed commands, its branch frame the new one); and
    "after_branch_frames_only", "after" less the counterfactual prefixes (how much they take away)."""
    def observed(traj_id: str, start: int, end: int) -> list[tuple[tuple[str, int], str]]:
        return [((traj_id, p.frame), p.executed.value) for p in decision_points(ctx, traj_id, start, end)]

    hindsight = [sample for row in ctx.logs["filter"].rows()
                 if row["status"] == "kept" and row["trajectory"] in ctx.trajectories
                 for sample in episode_samples(observed(row["trajectory"], row["start"], row["end"]), row["kept"])]
    branches, prefixes = [], []
    for row in ctx.logs["actions"].rows():
        if row["status"] == "kept" and row["trajectory"] in ctx.trajectories:
            (window_start, window_end), b = row["window"], row["frame"]
            start = counterfactual_start(ctx.config, (window_start, window_end), b)
            acts = [(o, c) for o, c in observed(row["trajectory"], window_start, window_end) if start <= o[1] < b]
            branches += episode_samples([((row["trajectory"], b), row["command"])], [row["instruction"]])
            prefixes += episode_samples(acts, [row["instruction"]])
    atomic = [sample for traj_id, segments in ctx.segments.items() for s in segments
              for sample in episode_samples([((traj_id, s.start), s.command.value)], [s.command.value])]
    return {"before": hindsight, "after": hindsight + prefixes + branches + atomic,
            "after_branch_frames_only": hindsight + branches + atomic}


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
                    "rejected": {"outside_band": 0, **collections.Counter(
                        r.get("reason") or "outside_band" for r in actions if r["status"] != "kept")}},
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
        "information": {name: bound(samples) for name, samples in _samples(ctx).items()},
        "vlm_usage": ctx.vlm.usage(VLM_STAGES),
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
    vlm = report["vlm_usage"]
    cost = "not reported" if vlm["cost_usd"] is None else f"${vlm['cost_usd']:.4f}"
    lines += ["", "## VLM", "", f"- {vlm['backend']}: {vlm['answers']} answers, {vlm['input_tokens']} input and "
              f"{vlm['output_tokens']} output tokens reported, cost {cost}; {vlm['unanswered']} requests unanswered"]
    lines += _information_markdown(report["information"])
    lines += ["", "## Counterfactual branches", ""]
    if not report["figures"]:
        lines.append("No decision point has kept counterfactual chunks of two or more different commands.")
    for figure in report["figures"]:
        branches = "; ".join(f"{b['command']}: \"{b['instruction']}\"" for b in figure["branches"])
        lines += [f"![{figure['trajectory']} frame {figure['frame']}]({figure['file']})", "",
                  f"{figure['trajectory']}, frame {figure['frame']}: executed {figure['executed']}; "
                  f"counterfactual {branches}.", ""]
    return "\n".join(lines).rstrip("\n") + "\n"


INFORMATION_ROWS: tuple[tuple[str, str], ...] = (
    ("h_command_given_observation", "H(l^a \\| o), bits"),  # "\\|": a bar inside a Markdown table cell
    ("h_command_given_instruction_observation", "H(l^a \\| l, o), bits"),
    ("lower_bound", "H(l^a \\| o) - H(l^a \\| l, o), bits"),
    ("samples", "samples (episode, decision point, instruction)"),
    ("observations", "observations (decision points)"),
    ("observations_with_several_commands", "observations with 2+ commands"),
    ("mean_commands_per_observation", "distinct commands per observation, mean"),
)


def _information_markdown(information: dict[str, dict[str, Any]]) -> list[str]:
    lines = ["", "## Information bound", "",
             "The paper's lower bound I(a; l | o) >= H(l^a | o) - H(l^a | l, o), estimated on the original data "
             "(before: hindsight windows with the atomic commands they execute), on the augmented dataset (after: "
             "hindsight, counterfactual and atomic episodes), and on the latter without the counterfactual prefixes "
             "(a counterfactual episode's frames before its branch, labeled with its instruction and the executed "
             "commands).", "",
             "| | " + " | ".join(name.replace("_", " ") for name in information) + " |",
             "|---|" + "---|" * len(information)]
    for key, label in INFORMATION_ROWS:
        lines.append(f"| {label} | " + " | ".join(str(result[key]) for result in information.values()) + " |")
    lines += ["", "Estimator (cast_jax.augment.information): plug-in entropies of the weighted empirical distribution. "
              "o is the identity of a decision point (trajectory, frame of a segment start); l is the instruction, "
              "case-folded with punctuation dropped; l^a is the atomic command executed from o (the segment's, or "
              "the counterfactual's at its branch frame). Each episode is one sample at every decision point it "
              "observes and acts from, its weight split over its instructions.", "",
              "Limits: with identity observations the original data, one executed command per frame, scores 0 by "
              "construction; plug-in entropies are biased low with the few samples per decision point; an "
              "instruction seen once at an observation determines its command, so H(l^a | l, o) is near 0 largely by "
              "construction; where it is above 0, an instruction labels two commands at one frame (e.g. a "
              "counterfactual's prefix carries its instruction with the executed command, and the same text is "
              "another branch there); the number bounds I(a; l | o) only if the command is a function of the action."]
    return lines


def write(ctx: Context, episodes: dict[str, int]) -> dict[str, Any]:
    report = build(ctx, episodes)
    executed = {(r["trajectory"], r["frame"]): r["executed"] for r in ctx.logs["counterfactual"].rows()}
    report["figures"] = figures.write(ctx.out, ctx.trajectories, ctx.segments,
                                      (r for r in ctx.logs["actions"].rows() if r["status"] == "kept"), executed)
    for name, text in (("report.json", json.dumps(report, indent=2) + "\n"), ("report.md", markdown(report))):
        path: Path = ctx.out / name
        tmp = path.with_suffix(".tmp")
        tmp.write_text(text)
        tmp.replace(path)
    return report
