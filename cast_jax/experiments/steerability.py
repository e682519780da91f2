"""The paper's steerability experiment from scratch in the synthetic world: CAST vs the Standard VLA.

    python -m cast_jax.experiments.steerability --out=DIR [--seeds=3] [--scale=tiny|demo|sim] [--arms=...]
        [--trials=K]

Per seed s (under DIR/seed{s}):
  1. the scripted explorer drives the scale's trajectories (generated/, as in cast_jax.demo);
  2. the atomic policy (configs/atomic.py demo variant) trains on them (atomic/);
  3. cast_jax.augment labels them with the oracle VLM (augmented/; the noisy-VLM and planner-action ablations
     get their own folders);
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
import shutil
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import ml_collections

from cast_jax import cli
from cast_jax.errors import InputError
from cast_jax.experiments import arms as arms_lib
from cast_jax.experiments import report, scales

EXPERIMENT = "experiment.json"
FORMAT = "cast_jax.experiments.steerability/1"
STAGES = "stages"  # DIR/seed{s}/stages/<stage>.json: a finished stage and its wall time


class ExperimentFolderError(InputError, FileExistsError):
    """--out holds another experiment (other settings) or something that is not an experiment."""


def _log(started: float, message: str) -> None:
    print(f"[steerability {time.perf_counter() - started:5.0f} s] {message}", flush=True)


# --- the command line -----------------------------------------------------------------------------------------

def parse_args(argv: Sequence[str]) -> dict[str, Any]:
    values = {"out": "", "seeds": "3", "scale": "tiny", "arms": "default", "trials": ""}
    for arg in argv:
        key, eq, value = arg.partition("=")
        if not key.startswith("--") or key[2:] not in values or not eq:
            raise cli.UsageError(f"unknown argument {arg!r} (expected --out=DIR, --seeds=N, --scale="
                                 f"{'|'.join(scales.SCALES)}, --arms=NAMES|default|all, --trials=K)")
        values[key[2:]] = value
    if not values["out"]:
        raise cli.UsageError("--out=DIR is required (the experiment's folder; a rerun into it resumes)")
    for key in ("seeds", "trials"):
        if values[key] and (not values[key].isdecimal() or int(values[key]) < 1):
            raise cli.UsageError(f"--{key}={values[key]}: expected a positive whole number")
    if values["scale"] not in scales.SCALES:
        raise cli.UsageError(f"--scale={values['scale']}: unknown scale; expected one of {', '.join(scales.SCALES)}")
    scale = scales.SCALES[values["scale"]]
    return {"out": Path(values["out"]), "scale": scale, "seeds": int(values["seeds"]),
            "arms": arms_lib.parse_arms(values["arms"]),
            "trials": int(values["trials"]) if values["trials"] else scale.trials}


def settings_of(args: dict[str, Any]) -> dict[str, Any]:
    """What DIR/experiment.json records: everything that changes what the experiment computes."""
    return {"format": FORMAT, "scale": args["scale"].name, "scale_definition": args["scale"].as_dict(),
            "seeds": args["seeds"], "arms": list(args["arms"]), "trials": args["trials"]}


def check_folder(out: Path, settings: dict[str, Any]) -> bool:
    """True when `out` is this experiment's folder (resume); False when new or empty; raises otherwise."""
    if not out.exists():
        return False
    if not out.is_dir():
        raise ExperimentFolderError(f"--out={out}: not a folder")
    path = out / EXPERIMENT
    if not path.is_file():
        if any(out.iterdir()):
            raise ExperimentFolderError(f"--out={out} holds files but no {EXPERIMENT}: not an experiment's folder; "
                                        "choose a new or empty folder")
        return False
    try:
        found = json.loads(path.read_text())
    except ValueError as e:
        raise ExperimentFolderError(f"{path}: unreadable ({e})") from e
    differing = sorted(k for k in set(found) | set(settings) if found.get(k) != settings.get(k))
    if differing:
        detail = "; ".join(f"{k}: {found.get(k)!r} there, {settings.get(k)!r} now" for k in differing)
        raise ExperimentFolderError(f"--out={out} holds an experiment with other settings (differing keys: "
                                    f"{', '.join(differing)}; {detail}); rerun with the same settings to resume, "
                                    "or choose a new folder")
    return True


# --- stages ---------------------------------------------------------------------------------------------------

class Stages:
    """DIR/seed{s}/stages/<name>.json: written when a stage finishes (with its wall time and what it reports)."""

    def __init__(self, root: Path, seed: int, started: float, log: Callable[[float, str], None] | None = None) -> None:
        self.dir, self.seed, self.started = root / STAGES, seed, started
        self.log = log or _log

    def record(self, name: str) -> dict[str, Any] | None:
        path = self.dir / f"{name}.json"
        return json.loads(path.read_text()) if path.is_file() else None

    def run(self, name: str, work: Callable[[], dict[str, Any] | None], what: str) -> dict[str, Any] | None:
        """Runs `work` unless the stage finished before; returns its record. `work` returning None means it
        stopped early (a preempted trainer): nothing is recorded and the caller stops."""
        done = self.record(name)
        if done is not None:
            self.log(self.started, f"seed {self.seed}: {what}: done before ({done['seconds']:.0f} s), skipped")
            return done
        self.log(self.started, f"seed {self.seed}: {what} ...")
        start = time.perf_counter()
        result = work()
        if result is None:
            return None
        record = {"seconds": round(time.perf_counter() - start, 2), **result}
        self.dir.mkdir(parents=True, exist_ok=True)
        tmp = self.dir / f"{name}.json.tmp"
        tmp.write_text(json.dumps(record, indent=2, sort_keys=True) + "\n")
        tmp.replace(self.dir / f"{name}.json")
        self.log(self.started, f"seed {self.seed}: {what}: done in {record['seconds']:.0f} s")
        return record

    def seconds(self) -> dict[str, float]:
        if not self.dir.is_dir():
            return {}
        records = ((p.stem, json.loads(p.read_text())) for p in sorted(self.dir.glob("*.json"), key=_mtime))
        return {name: r["seconds"] for name, r in records}


def _mtime(path: Path) -> float:
    return path.stat().st_mtime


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


def last_evaluation(workdir: Path) -> dict[str, float]:
    """The trainer's last validation metrics ("val/..." keys) in workdir/metrics.jsonl; {} when it never evaluated."""
    path = workdir / "metrics.jsonl"
    if not path.is_file():
        return {}
    found: dict[str, float] = {}
    for line in path.read_text().splitlines():
        row = json.loads(line)
        values = {k: v for k, v in row.items() if k.startswith("val/")}
        if values:
            found = values
    return found


def _trained(config: ml_collections.ConfigDict) -> dict[str, Any] | None:
    from cast_jax.train import loop

    summary = loop.train(config)
    if summary["preempted"] or summary["step"] < config.num_steps:
        return None
    return {"step": summary["step"], "metrics": summary["metrics"]}


def arm_config(scale: scales.Scale, arm: arms_lib.Arm, workdir: Path, data_dir: Path, corpus: Path, seed: int,
               cache_dir: Path) -> ml_collections.ConfigDict:
    from cast_jax import demo

    c = scales.nav_config(scale)
    c.workdir, c.seed, c.cache_dir = str(workdir), seed, str(cache_dir)
    c.data.data_dir, c.data.datasets, c.tokenizer.train_corpus = str(data_dir), demo.DATASET, str(corpus)
    c.data.branch_weights = ml_collections.ConfigDict(dict(arm.branch_weights))
    c.lock()
    return c


def evaluate(policy: Any, out: Path, scale: scales.Scale, trials: int, seed: int, name: str) -> dict[str, Any]:
    """The closed-loop benchmark into out (via a scratch folder, so a killed evaluation leaves no results.json)."""
    from cast_jax.sim import run_evaluation

    scratch = out.with_name(out.name + ".partial")
    shutil.rmtree(scratch, ignore_errors=True)
    results = run_evaluation(policy, scratch, tasks=list(scale.tasks) if scale.tasks else None, trials=trials,
                             seed=seed, image_size=scale.image_size, policy_name=name,
                             progress=sys.stderr.isatty())
    shutil.rmtree(out, ignore_errors=True)
    scratch.replace(out)
    return results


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
    stages = Stages(root, seed, started)
    fields = demo_fields(scale, seed, cache)
    chosen = [arms_lib.ARMS[a] for a in args["arms"]]
    trained = [a for a in chosen if a.trained]

    src = root / demo.GENERATED / "data"
    stages.run("explore", lambda: (demo.explore(root, fields), {"trajectories": scale.num_trajectories})[1],
               f"explore {scale.num_trajectories} trajectories at {scale.image_size} px")
    atomic = demo.atomic_config(root, fields)
    needs_atomic = bool(trained) or any(a.baseline == "hierarchical" for a in chosen)
    if needs_atomic and stages.run("atomic", lambda: _trained(atomic),
                                   f"atomic policy, {atomic.num_steps} steps in {atomic.workdir}") is None:
        return SeedResults(finished=False)

    datasets: dict[str, tuple[Path, Path, dict[str, Any]]] = {}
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
        datasets[aug.name] = (Path(config.out) / "tfds", corpus, record)

    results = SeedResults()
    for arm in chosen:
        workdir = root / arm.name
        results_file = workdir / "eval" / "results.json"
        if arm.trained:
            data_dir, corpus, record = datasets[arm.augmentation.name]
            results.information[arm.name] = record.get("information", {}).get(arm.information)
            config = arm_config(scale, arm, workdir, data_dir, corpus, seed, cache)
            if stages.run(f"train_{arm.name}", lambda config=config: _trained(config),
                          f"train {arm.name} ({config.num_steps} steps, batch {config.batch_size})") is None:
                results.finished = False
                return results
            results.diagnostics[arm.name] = last_evaluation(workdir)
        if results_file.is_file():
            _log(started, f"seed {seed}: evaluate {arm.name}: done before, skipped")
            results.evaluations[arm.name] = json.loads(results_file.read_text())
            continue

        def evaluation(arm=arm, workdir=workdir) -> dict[str, Any]:
            policy = make_policy(arm, workdir, atomic.workdir)
            found = evaluate(policy, workdir / "eval", scale, args["trials"], seed, arm.name)
            results.evaluations[arm.name] = found
            return {"overall": found["overall"]}

        stages.run(f"eval_{arm.name}", evaluation, f"evaluate {arm.name}")
    return results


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
    resuming = check_folder(out, settings)
    out.mkdir(parents=True, exist_ok=True)
    if not resuming:
        (out / EXPERIMENT).write_text(json.dumps(settings, indent=2, sort_keys=True) + "\n")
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
        stage_seconds[seed] = Stages(out / f"seed{seed}", seed, started).seconds()

    chosen = [arms_lib.ARMS[a] for a in arms_lib.ordered(list(evaluations))]
    results = report.summarize(
        settings, {a.name: evaluations[a.name] for a in chosen},
        descriptions={a.name: a.description for a in chosen}, information=information,
        information_source={a.name: a.information + (f" ({a.information_note})" if a.information_note else "")
                            for a in chosen if a.trained},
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
