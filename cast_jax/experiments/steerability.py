"""The paper's steerability experiment from scratch in the synthetic world: CAST vs the Standard VLA.

    python -m cast_jax.experiments.steerability --out=DIR [--seeds=3] [--scale=tiny|demo|sim] [--arms=...]
        [--trials=K]

Per seed s (under DIR/seed{s}):
  1. the scripted explorer drives the scale's trajectories (generated/, as in cast_jax.demo);
  2. the atomic policy (configs/atomic.py demo variant) trains on them (atomic/);
  3. cast_jax.augment labels them with the oracle VLM (augmented/; the noisy-VLM and planner-action ablations
     get their own folders); the planner_demos arm's data is the privileged planner driving the benchmark's own
     tasks in other worlds instead (planner_demos/, cast_jax.sim.demonstrations);
  4. every trained arm trains the scale's nav config on its dataset (DIR/seed{s}/{arm}, an ordinary trainer
     workdir: same model, steps, batch and seed for all arms);
  5. every arm, baselines included, runs the closed-loop benchmark (DIR/seed{s}/{arm}/eval/results.json).
Then DIR/results.{json,md,png} pool the seeds and trials (cast_jax.experiments.report).

--arms: comma-separated names (cast_jax.experiments.arms.ARMS), `default` (standard, cast and the baselines)
or `all` (default plus the ablations). A killed run continues where it stopped: finished stages are recorded
under DIR/seed{s}/stages/, trainers resume from their checkpoints, finished evaluations are kept. DIR/experiment.json
records the settings; a rerun with other settings into the same DIR is refused before any work.
"""

from __future__ import annotations

import dataclasses
import json
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import ml_collections

from cast_jax import cli
from cast_jax.experiments import arms as arms_lib
from cast_jax.experiments import report, runs, scales

FORMAT = "cast_jax.experiments.steerability/1"
GROUNDING = "grounding.json"  # beside a trained arm's eval/results.json
DEMONSTRATIONS = "planner_demos"  # the planner_demos arm's data folder under DIR/seed{s}
_log = runs.logger("steerability")


def parse_args(argv: Sequence[str]) -> dict[str, Any]:
    return runs.parse_args(argv, scales=scales.SCALES, default_scale="tiny", default_seeds=3,
                           parse_arms=arms_lib.parse_arms, arms_help="NAMES|default|all")


def settings_of(args: dict[str, Any]) -> dict[str, Any]:
    return runs.settings_of(FORMAT, args)


def demo_fields(scale: scales.Scale, seed: int, cache_dir: Path) -> ml_collections.ConfigDict:
    """The fields cast_jax.demo's explore / atomic_config read, for this scale and seed."""
    return ml_collections.ConfigDict({"seed": seed, "cache_dir": str(cache_dir), "demo": {
        "num_trajectories": scale.num_trajectories, "image_size": scale.image_size,
        "atomic_steps": scale.atomic_steps, "augment": scale.augment_variant}})


def augment_config(scale: scales.Scale, augmentation: arms_lib.Augmentation, root: Path, src: Path,
                   atomic_workdir: str, seed: int) -> ml_collections.ConfigDict:
    from configs import augment

    c = augment.get_config(scale.augment_variant)
    c.src, c.out, c.seed, c.atomic_policy = str(src), str(root / augmentation.folder), seed, atomic_workdir
    from cast_jax import demo

    c.name = demo.DATASET
    c.progress = sys.stderr.isatty()
    for dotted, value in augmentation.overrides:
        *parents, leaf = dotted.split(".")
        node = c
        for key in parents:
            node = node[key]
        node[leaf] = value
    return c


@dataclasses.dataclass(frozen=True)
class ArmData:
    """A trained arm's dataset: TFDS data_dir, dataset name, tokenizer corpus, and its stage's record."""

    data_dir: Path
    name: str
    corpus: Path
    record: dict[str, Any]


def arm_config(scale: scales.Scale, arm: arms_lib.Arm, workdir: Path, data: ArmData, seed: int,
               cache_dir: Path) -> ml_collections.ConfigDict:
    c = scales.nav_config(scale)
    c.workdir, c.seed, c.cache_dir = str(workdir), seed, str(cache_dir)
    c.data.data_dir, c.data.datasets, c.tokenizer.train_corpus = str(data.data_dir), data.name, str(data.corpus)
    c.data.branch_weights = ml_collections.ConfigDict(dict(arm.branch_weights))
    c.lock()
    return c


@dataclasses.dataclass
class SeedResults:
    """What one seed's stages produced, per arm."""

    evaluations: dict[str, dict[str, Any]] = dataclasses.field(default_factory=dict)  # run_evaluation's results
    information: dict[str, float | None] = dataclasses.field(default_factory=dict)  # trained arms' MI bound (bits)
    diagnostics: dict[str, dict[str, float]] = dataclasses.field(default_factory=dict)  # trained arms' val metrics
    finished: bool = True  # False: a trainer stopped early (preemption); rerun to resume


def run_seed(args: dict[str, Any], seed: int, started: float) -> SeedResults:
    """Every stage of one seed, each skipped when it finished before."""
    from cast_jax import demo

    scale, out = args["scale"], args["out"]
    root, cache = out / f"seed{seed}", out / "cache"
    stages = runs.Stages(root, seed, started, _log)
    fields = demo_fields(scale, seed, cache)
    chosen = [arms_lib.ARMS[a] for a in args["arms"]]
    trained = [a for a in chosen if a.trained]

    src = root / demo.GENERATED / "data"
    stages.run("explore", lambda: (demo.explore(root, fields), {"trajectories": scale.num_trajectories})[1],
               f"explore {scale.num_trajectories} trajectories at {scale.image_size} px")
    atomic = scales.apply_overrides(demo.atomic_config(root, fields), scale.atomic_overrides,
                                    f"scale {scale.name}: atomic:demo")
    needs_atomic = bool(trained) or any(a.baseline == "hierarchical" for a in chosen)
    if needs_atomic and stages.run("atomic", lambda: runs.train_to_end(atomic),
                                   f"atomic policy, {atomic.num_steps} steps in {atomic.workdir}") is None:
        return SeedResults(finished=False)

    datasets: dict[str, ArmData] = {}
    for aug in arms_lib.augmentations(a.name for a in trained):
        config = augment_config(scale, aug, root, src, atomic.workdir, seed)
        corpus = root / f"instructions_{aug.folder}.txt"

        def augment(config=config, corpus=corpus) -> dict[str, Any]:
            from cast_jax.augment import pipeline
            from cast_jax.augment.corpus import instruction_corpus

            summary = pipeline.run(config)
            tmp = corpus.with_suffix(".tmp")
            tmp.write_text("\n".join(instruction_corpus(config.out)) + "\n")
            tmp.replace(corpus)
            return {"episodes": summary["episodes"],
                    "information": {k: v["lower_bound"] for k, v in summary["information"].items()},
                    "label_accuracy": summary["label_accuracy"]}

        record = stages.run(f"augment_{aug.folder}", augment, f"augment ({aug.name}) into {config.out}")
        datasets[aug.name] = ArmData(Path(config.out) / "tfds", demo.DATASET, corpus, record)
    if any(a.demonstrations for a in trained):
        from cast_jax.sim import demonstrations

        folder = root / DEMONSTRATIONS
        record = stages.run("demonstrations", lambda: {"episodes": demonstrations.write(
            folder, scale.demo_worlds, seed=seed, image_size=scale.image_size, tasks=scale.tasks,
            progress=sys.stderr.isatty())},
            f"planner demonstrations, {scale.demo_worlds} worlds per task, into {folder}")
        datasets[DEMONSTRATIONS] = ArmData(folder / "tfds", demonstrations.DATASET, folder / demonstrations.CORPUS,
                                           record)

    results = SeedResults()
    for arm in chosen:
        workdir, config = root / arm.name, None
        if arm.trained:
            data = datasets[DEMONSTRATIONS if arm.demonstrations else arm.augmentation.name]
            if arm.information:  # the planner's demonstrations have no information bound
                results.information[arm.name] = data.record.get("information", {}).get(arm.information)
            config = arm_config(scale, arm, workdir, data, seed, cache)
        found, diagnostics = runs.run_arm(
            stages, arm.name, workdir, config,
            lambda scratch, arm=arm, workdir=workdir: run_evaluation_of(arm, workdir, atomic.workdir, scratch, scale,
                                                                       args["trials"], seed))
        if found is None:
            results.finished = False
            return results
        results.evaluations[arm.name] = found
        if arm.trained:
            results.diagnostics[arm.name] = {**diagnostics, **grounding_of(workdir / "eval")}
    return results


def run_evaluation_of(arm: arms_lib.Arm, workdir: Path, atomic_workdir: str, out: Path, scale: scales.Scale,
                      trials: int, seed: int) -> dict[str, Any]:
    """The closed-loop benchmark of one arm into out; for a trained arm also the grounding probe
    (out/grounding.json, cast_jax.sim.grounding)."""
    from cast_jax.sim import run_evaluation

    policy = make_policy(arm, workdir, atomic_workdir)
    results = run_evaluation(policy, out, tasks=list(scale.tasks) if scale.tasks else None, trials=trials,
                             seed=seed, image_size=scale.image_size, policy_name=arm.name,
                             progress=sys.stderr.isatty())
    if arm.trained:
        from cast_jax.sim.grounding import run_probe

        probe = run_probe(policy, seed=seed, image_size=scale.image_size)
        (out / GROUNDING).write_text(json.dumps(probe, indent=2) + "\n")
    return results


def grounding_of(eval_dir: Path) -> dict[str, float]:
    """The grounding probe's summary from eval_dir/grounding.json as diagnostics ({} when there is none)."""
    path = eval_dir / GROUNDING
    if not path.is_file():
        return {}
    probe = json.loads(path.read_text())
    return {f"grounding/{k}": probe[k] for k in ("accuracy", "same_side")}


def make_policy(arm: arms_lib.Arm, workdir: Path, atomic_workdir: str) -> Any:
    """What run_evaluation drives: a trained arm's VLA, a built-in baseline, or the hierarchical one."""
    if arm.trained:
        from cast_jax import policies

        return policies.load(workdir).act
    if arm.baseline == "hierarchical":
        from cast_jax.policies import HierarchicalPolicy

        return HierarchicalPolicy.load(atomic_workdir)
    from cast_jax.sim.policies import BUILTIN_POLICIES

    return BUILTIN_POLICIES[arm.baseline]()


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(sys.argv[1:] if argv is None else argv)
    started = time.perf_counter()
    scale, out = args["scale"], args["out"]
    if any(arms_lib.ARMS[a].trained for a in args["arms"]):
        scales.nav_config(scale)  # a scale whose nav variant does not exist fails here, before any work
    settings = settings_of(args)
    resuming = runs.open_folder(out, settings)
    _log(started, f"{'resuming' if resuming else 'starting'} the steerability experiment in {out}: scale "
                  f"{scale.name}, seeds 0..{args['seeds'] - 1}, arms {', '.join(args['arms'])}, "
                  f"{args['trials']} trial(s) per task")

    evaluations: dict[str, dict[int, dict[str, Any]]] = {}
    information: dict[str, dict[int, float | None]] = {}
    diagnostics: dict[str, dict[int, dict[str, float]]] = {}
    stage_seconds: dict[int, dict[str, float]] = {}
    for seed in range(args["seeds"]):
        found = run_seed(args, seed, started)
        if not found.finished:
            _log(started, f"seed {seed}: a trainer stopped early (preemption notice); rerun the same command to "
                          "resume")
            return 1
        for into, values in ((evaluations, found.evaluations), (information, found.information),
                             (diagnostics, found.diagnostics)):
            for arm, value in values.items():
                into.setdefault(arm, {})[seed] = value
        stage_seconds[seed] = runs.Stages(out / f"seed{seed}", seed, started, _log).seconds()

    chosen = [arms_lib.ARMS[a] for a in arms_lib.ordered(list(evaluations))]
    results = report.summarize(
        settings, {a.name: evaluations[a.name] for a in chosen},
        descriptions={a.name: a.description for a in chosen}, information=information,
        information_source={a.name: a.information + (f" ({a.information_note})" if a.information_note else "")
                            for a in chosen if a.trained and a.information},
        diagnostics=diagnostics, stages=stage_seconds, wall_seconds=round(time.perf_counter() - started, 1))
    report.write(results, out)
    d = results["difference"]
    if d and "overall" in d:
        _log(started, f"cast - standard overall: {100 * d['overall']['difference']:+.1f} pts, 95% "
                      f"[{100 * d['overall']['ci95'][0]:+.1f}, {100 * d['overall']['ci95'][1]:+.1f}]")
    _log(started, f"done; {out / 'results.md'}, results.json, results.png")
    return 0


if __name__ == "__main__":
    sys.exit(cli.run(main))
