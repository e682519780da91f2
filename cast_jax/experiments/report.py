"""The experiment's results: DIR/results.json, DIR/results.md and DIR/results.png.

`summarize` pools each arm's closed-loop evaluations (one cast_jax.sim.run_evaluation result per seed) over
seeds and trials, per category and overall, with 95% Wilson intervals, and the CAST - Standard difference
with Newcombe's interval; `markdown` and `plot` render that structure, which is all they read. The groups, the
title and the closing explanation default to navigation's; the manipulation experiment
(cast_jax.experiments.manipulation) passes its own.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from cast_jax.experiments.statistics import newcombe, wilson

CATEGORIES = ("object", "referential", "continuous")
GROUPS = (*CATEGORIES, "overall")
DIFFERENCE = ("cast", "standard")  # the paper's comparison: CounterfactualVLA - Standard VLA
# The trainer's validation metrics the diagnostics table shows, when an arm's run logged them (cast_jax.tasks.vla).
DIAGNOSTICS = ("val/loss", "val/decoded_action_l1", "val/uses/image", "val/uses/instruction", "val/steer/all",
               "val/steer/branch/hindsight", "val/steer/branch/counterfactual", "val/steer/branch/atomic",
               "grounding/accuracy", "grounding/same_side")

TITLE = "Steerability experiment: CounterfactualVLA (CAST) vs Standard VLA"
FORMAT = "cast_jax.experiments.steerability/1"
MEANING = ("Each trial drives the policy closed loop in a held-out synthetic world (cast_jax.sim) from a seeded "
           "start, with the task's instruction; success means the task's detector fired (object: ended within "
           "0.5 m of the named object; referential: reached the named side or object; continuous: stayed within "
           "1 m of the named structure for 2 m or more) without touching anything else, within the step budget. "
           "Trained arms share the model, steps, batch and seed and differ only in their training data. The "
           "baselines bracket the scale: `oracle` is the privileged planner (what the tasks allow), `forward` "
           "drives straight and `random` draws random arcs (what ignoring the instruction scores), and "
           "`hierarchical` runs the atomic policy under a privileged command chooser. An interval that spans "
           "the baselines' rates, or a difference interval that contains 0, means this run cannot tell the "
           "arms apart; small scales (tiny, demo) check the machinery, not the paper's claim.")


def _rate(k: int, n: int) -> dict[str, Any]:
    interval = wilson(k, n)
    return {"successes": k, "trials": n, "rate": round(interval.estimate, 4),
            "ci95": [round(interval.low, 4), round(interval.high, 4)]}


def _counts(evaluation: Mapping[str, Any], group: str) -> tuple[int, int]:
    tally = evaluation["overall"] if group == "overall" else evaluation["categories"].get(group)
    return (0, 0) if tally is None else (int(tally["successes"]), int(tally["trials"]))


def summarize(settings: Mapping[str, Any], evaluations: Mapping[str, Mapping[int, Mapping[str, Any]]], *,
              descriptions: Mapping[str, str] | None = None,
              information: Mapping[str, Mapping[int, float | None]] | None = None,
              information_source: Mapping[str, str] | None = None,
              diagnostics: Mapping[str, Mapping[int, Mapping[str, float]]] | None = None,
              stages: Mapping[int, Mapping[str, float]] | None = None,
              wall_seconds: float | None = None, groups: tuple[str, ...] = GROUPS, title: str = TITLE,
              meaning: str = MEANING, format: str = FORMAT, plot_title: str = "steerability") -> dict[str, Any]:
    """evaluations: arm -> seed -> run_evaluation's results ({"overall", "categories": {group: tally}, "tasks"});
    information: arm -> seed -> the training data's MI bound (bits); diagnostics: arm -> seed -> the trainer's last
    validation metrics; groups: the categories reported, "overall" among them. Returns the results.json
    structure."""
    arms: dict[str, Any] = {}
    for arm, by_seed in evaluations.items():
        pooled: dict[str, Any] = {}
        for group in groups:
            k = sum(_counts(r, group)[0] for r in by_seed.values())
            n = sum(_counts(r, group)[1] for r in by_seed.values())
            if n:
                pooled[group] = _rate(k, n)
        per_seed = {str(seed): {g: _rate(*_counts(r, g)) for g in groups if _counts(r, g)[1]}
                    for seed, r in sorted(by_seed.items())}
        tasks: dict[str, Any] = {}
        for r in by_seed.values():
            for name, t in r["tasks"].items():
                entry = tasks.setdefault(name, {"category": t["category"], "instruction": t["instruction"],
                                                "successes": 0, "trials": 0})
                entry["successes"] += int(t["successes"])
                entry["trials"] += int(t["trials"])
        for entry in tasks.values():
            entry["rate"] = round(entry["successes"] / max(entry["trials"], 1), 4)
        info = (information or {}).get(arm)
        arms[arm] = {
            "description": (descriptions or {}).get(arm, ""), "seeds": sorted(by_seed), **pooled,
            "per_seed": per_seed, "tasks": tasks,
            "information_bound_bits": None if info is None else {str(s): v for s, v in sorted(info.items())},
            "information_source": (information_source or {}).get(arm),
            "diagnostics": {str(seed): {k: round(float(v), 4) for k, v in sorted(m.items())}
                            for seed, m in sorted((diagnostics or {}).get(arm, {}).items())},
        }
    difference = None
    a, b = DIFFERENCE
    if a in arms and b in arms:
        difference = {"arms": [a, b]}
        for group in groups:
            if group in arms[a] and group in arms[b]:
                x, y = arms[a][group], arms[b][group]
                d = newcombe(x["successes"], x["trials"], y["successes"], y["trials"])
                difference[group] = {"difference": round(d.estimate, 4), "ci95": [round(d.low, 4), round(d.high, 4)]}
    return {"format": format, "settings": dict(settings), "title": title, "groups": list(groups), "arms": arms,
            "difference": difference, "meaning": meaning, "plot_title": plot_title,
            "stages": {str(s): dict(v) for s, v in sorted((stages or {}).items())}, "wall_seconds": wall_seconds}


def _cell(r: Mapping[str, Any] | None) -> str:
    if r is None:
        return "-"
    lo, hi = r["ci95"]
    return f"{r['successes']}/{r['trials']} = {100 * r['rate']:.0f}% [{100 * lo:.0f}, {100 * hi:.0f}]"


def markdown(results: Mapping[str, Any]) -> str:
    s, arms = results["settings"], results["arms"]
    groups = tuple(results.get("groups", GROUPS))  # the reported groups (navigation's by default)
    lines = [f"# {results.get('title', TITLE)}", "",
             f"Scale `{s.get('scale')}`, seeds {s.get('seeds')}, {s.get('trials')} trial(s) per task and seed; "
             "success k/n pooled over seeds and trials, rate, 95% Wilson interval in %.", "",
             "| arm | " + " | ".join(groups) + " |", "|---|" + "---|" * len(groups)]
    for arm, r in arms.items():
        lines.append(f"| {arm} | " + " | ".join(_cell(r.get(g)) for g in groups) + " |")
    d = results.get("difference")
    if d:
        cells = [("-" if g not in d else f"{100 * d[g]['difference']:+.0f} pts [{100 * d[g]['ci95'][0]:+.0f}, "
                  f"{100 * d[g]['ci95'][1]:+.0f}]") for g in groups]
        lines.append(f"| **{d['arms'][0]} - {d['arms'][1]}** | " + " | ".join(cells) + " |")
    lines += ["", "The difference row is CAST's success rate minus the Standard VLA's, in percentage points, with "
              "Newcombe's hybrid score interval (95%) from the two pooled Wilson intervals."]

    lines += ["", "## Per seed", "", "| arm | seed | " + " | ".join(groups) + " |", "|---|---|" + "---|" * len(groups)]
    for arm, r in arms.items():
        for seed, by_group in r["per_seed"].items():
            lines.append(f"| {arm} | {seed} | " + " | ".join(_cell(by_group.get(g)) for g in groups) + " |")

    names = list(dict.fromkeys(t for r in arms.values() for t in r["tasks"]))
    lines += ["", "## Per task", "", "| task | category | instruction | " + " | ".join(arms) + " |",
              "|---|---|---|" + "---|" * len(arms)]
    for name in names:
        first = next(r["tasks"][name] for r in arms.values() if name in r["tasks"])
        cells = [(f"{r['tasks'][name]['successes']}/{r['tasks'][name]['trials']}" if name in r["tasks"] else "-")
                 for r in arms.values()]
        lines.append(f"| {name} | {first['category']} | \"{first['instruction']}\" | " + " | ".join(cells) + " |")

    informed = {a: r for a, r in arms.items() if r.get("information_bound_bits")}
    seed_list = sorted({int(x) for r in informed.values() for x in r["information_bound_bits"]})
    if informed:
        lines += ["", "## Information in the training data", "",
                  "The augmentation report's lower bound H(l^a | o) - H(l^a | l, o) (bits) on the instruction's "
                  "information about the atomic command at decision points (cast_jax.augment.report), per seed.", "",
                  "| arm | report entry | " + " | ".join(f"seed {x}" for x in seed_list) + " |",
                  "|---|---|" + "---|" * len(seed_list)]
        for arm, r in informed.items():
            bits = r["information_bound_bits"]
            cells = ["-" if bits.get(str(x)) is None else f"{bits[str(x)]:.3f}" for x in seed_list]
            lines.append(f"| {arm} | {r.get('information_source') or ''} | " + " | ".join(cells) + " |")

    diagnosed = {a: r for a, r in arms.items() if r.get("diagnostics")}
    if diagnosed:
        shown = [k for k in DIAGNOSTICS if any(k in m for r in diagnosed.values() for m in r["diagnostics"].values())]
        lines += ["", "## Offline diagnostics", "",
                  "The trainer's last validation metrics, mean over seeds: token loss, the greedily decoded chunk's L1 "
                  "error (waypoint units), the input-dependence probe `uses/*`: how much the token loss rises (nats "
                  "per token) when every example gets another example's image or instruction (0 = that input is "
                  "ignored), the steerability probe `steer/*`: the mean absolute change of the "
                  "decoded (normalized) chunk when every example gets another example's instruction, per branch "
                  "(0 = the instruction is ignored); and the grounding probe (cast_jax.sim.grounding): the share of "
                  "chunks that head for the named one of a coloured pair in view (chance 0.5), and of poses where "
                  "both names head to the same side (1 = the colour word is ignored).", "",
                  "| arm | " + " | ".join(k.removeprefix("val/") for k in shown) + " |", "|---|" + "---|" * len(shown)]
        for arm, r in diagnosed.items():
            cells = []
            for k in shown:
                values = [m[k] for m in r["diagnostics"].values() if k in m]
                cells.append(f"{sum(values) / len(values):.3f}" if values else "-")
            lines.append(f"| {arm} | " + " | ".join(cells) + " |")

    lines += ["", "## Arms", ""] + [f"- **{a}**: {r['description']}" for a, r in arms.items()]
    lines += ["", "## Settings and wall time", "", "```", json.dumps(s, indent=1, sort_keys=True), "```", ""]
    for seed, stages in results.get("stages", {}).items():
        lines.append(f"- seed {seed}: " + ", ".join(f"{k} {v:.0f} s" for k, v in stages.items()))
    if results.get("wall_seconds") is not None:
        lines.append(f"- this invocation: {results['wall_seconds']:.0f} s")

    lines += ["", "## What the numbers mean", "", results.get("meaning", MEANING)]
    return "\n".join(lines) + "\n"



def plot(results: Mapping[str, Any], path: Path) -> None:
    """One group of bars per category and overall, one bar per arm, 95% Wilson intervals as error bars."""
    import matplotlib

    matplotlib.use("Agg")
    import numpy as np
    from matplotlib import pyplot as plt

    arms = results["arms"]
    groups = tuple(results.get("groups", GROUPS))
    fig, ax = plt.subplots(figsize=(max(7.0, 1.5 * len(groups)), 3.2))
    width = 0.8 / max(len(arms), 1)
    x = np.arange(len(groups))
    for i, (arm, r) in enumerate(arms.items()):
        rates = np.array([r[g]["rate"] if g in r else np.nan for g in groups])
        lows = np.array([r[g]["ci95"][0] if g in r else np.nan for g in groups])
        highs = np.array([r[g]["ci95"][1] if g in r else np.nan for g in groups])
        ax.bar(x - 0.4 + (i + 0.5) * width, 100 * rates, width, label=arm,
               yerr=100 * np.stack([rates - lows, highs - rates]), capsize=2, error_kw={"lw": 0.8})
    ax.set_xticks(x, groups, fontsize=8 if len(groups) > 4 else None)
    ax.set_ylim(0, 105)
    ax.set_ylabel("success (%)")
    ax.set_title(f"{results.get('plot_title', 'steerability')}, scale {results['settings'].get('scale')} "
                 "(95% Wilson intervals)", fontsize=9)
    ax.legend(fontsize=7, ncol=min(len(arms), 5), loc="upper center", bbox_to_anchor=(0.5, -0.12), frameon=False)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=80)
    plt.close(fig)


def write(results: Mapping[str, Any], out: Path) -> None:
    for name, text in (("results.json", json.dumps(results, indent=2) + "\n"), ("results.md", markdown(results))):
        tmp = out / f"{name}.tmp"
        tmp.write_text(text)
        tmp.replace(out / name)
    plot(results, out / "results.png")
