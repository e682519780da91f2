"""The paper's manipulation comparison from scratch in the tabletop world: CAST vs the Standard VLA.

    python -m cast_jax.experiments.manipulation --out=DIR [--seeds=1] [--scale=tiny|cpu] [--arms=...] [--trials=K]

Per seed s (under DIR/seed{s}):
  1. the scripted demonstrations (`cast_jax.tabletop.dataset`, seed s) in the Bridge layout with their subtask
     labels and scenes (demos/);
  2. the manipulation atomic policy (configs/atomic.py manip_tiny) trains on their subtask and move segments
     (atomic_data/, atomic/);
  3. `augment:manip` with the tabletop oracle VLM proposes counterfactual tasks at the subtask boundaries and
     draws their actions from the atomic policy (augmented/);
  4. both VLA arms train the same small PaliGemma-architecture model (configs/manip.py tabletop variants:
     same model, steps, batch, seed and tokenizer, trained on one instruction corpus) in ordinary trainer
     workdirs DIR/seed{s}/{arm}: `standard` on the Bridge-layout demonstrations (task instructions only),
     `cast` on the augmentation's output (the originals with their tasks + the counterfactual branches);
  5. every arm, baselines included, runs the tabletop closed loop (`cast_jax.tabletop.evaluation`, evaluation
     seed s, whose scenes differ from every demonstration's) into DIR/seed{s}/{arm}/eval/results.json.
Then DIR/results.{json,md,png} pool seeds and trials per group (without / with distractors, simple "pick up the
X" / complex "put the X in/on the Y") with 95% Wilson intervals and the CAST - Standard difference with its
Newcombe interval (cast_jax.experiments.report).

Resumable like cast_jax.experiments.steerability: finished stages are recorded under DIR/seed{s}/stages/,
trainers resume from their checkpoints, finished evaluations are kept, and DIR/experiment.json refuses a rerun
with other settings.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import ml_collections

from cast_jax import cli
from cast_jax.experiments import report, runs
from cast_jax.experiments.arms import Arm, Augmentation, parse_arms
from cast_jax.experiments.scales import TINY_ATOMIC_MODEL, apply_overrides

FORMAT = "cast_jax.experiments.manipulation/1"
DEMOS, ATOMIC_DATA, ATOMIC, AUGMENTED = "demos", "atomic_data", "atomic", "augmented"
DEMO_DATASET = "tabletop"  # the demonstrations' TFDS name (what the Standard arm reads)
CAST_DATASET = "cast_augmented"  # the augmentation's TFDS name (what the CAST arm reads)
CORPUS = "instructions.txt"  # both arms' tokenizer corpus, under DIR/seed{s}

DEMONSTRATIONS = Augmentation("demonstrations", DEMOS)  # the Bridge-layout demonstrations themselves
ORACLE = Augmentation("tabletop_oracle", AUGMENTED)  # augment:manip with the tabletop oracle
NO_BRANCHES = {"hindsight": 1.0, "counterfactual": 0.0, "atomic": 0.0}
CAST_BRANCHES = {"hindsight": 1.0, "counterfactual": 1.0, "atomic": 0.0}  # configs/manip.py's mixture
ARMS: dict[str, Arm] = {a.name: a for a in (
    Arm("standard", "Standard VLA: the Bridge-layout demonstrations with their task instructions", NO_BRANCHES,
        DEMONSTRATIONS, information=""),
    Arm("cast", "CounterfactualVLA (CAST): the demonstrations + counterfactual tasks with atomic-policy actions",
        CAST_BRANCHES, ORACLE, information=""),
    Arm("oracle", "privileged planner (upper bound)", baseline="oracle"),
    Arm("guess", "privileged planner deaf to names: knows pick from put, guesses which items", baseline="guess"),
    Arm("mean", "the demonstrations' mean action, always", baseline="mean"),
    Arm("random", "random deltas, the gripper flipping now and then", baseline="random"),
)}
DEFAULT = tuple(ARMS)
VARIANT = {"standard": "tabletop_standard", "cast": "tabletop"}  # configs/manip.py variant per trained arm
# The groups reported: without / with distractors, then per category and variant, then overall.
GROUPS = ("clean", "distractors", "simple/clean", "simple/distractors", "complex/clean", "complex/distractors",
          "overall")
TITLE = "Manipulation experiment: CounterfactualVLA (CAST) vs Standard VLA (tabletop world)"
MEANING = (
    "Each trial runs the policy closed loop in a held-out tabletop scene (cast_jax.tabletop) from a seeded start "
    "pose, with the task's instruction, at 5 Hz: a pick succeeds while the named object is held lifted, a put once "
    "it rests in or on the named vessel (for 3 consecutive steps, or at the end of the step budget). Without "
    "distractors the scene holds only the target object and one vessel, so the view alone says what to do; with "
    "distractors it holds four objects and three vessels sharing the target's kind or colour, so only the "
    "instruction does. Trained arms share the model, tokenizer, steps, batch and seed and differ only in their "
    "data. `oracle` is the privileged planner (what the tasks allow), `guess` the planner deaf to names (what "
    "reading the scene but not the instruction reaches), `mean` and `random` blind baselines. A difference "
    "interval that contains 0 means this run cannot tell the arms apart; the tiny scale checks the machinery, "
    "not the paper's claim (about 2x success with distractors).")


@dataclasses.dataclass(frozen=True)
class Scale:
    name: str
    episodes: int  # training demonstrations per seed (plus val_episodes held out)
    val_episodes: int
    image_size: int  # demonstration frames and the evaluation camera, pixels
    atomic_steps: int  # training steps of the atomic policy (configs/atomic.py manip_tiny)
    atomic_overrides: tuple[tuple[str, Any], ...] = ()
    vla_overrides: tuple[tuple[str, Any], ...] = ()  # applied to both configs/manip.py tabletop variants
    augment_overrides: tuple[tuple[str, Any], ...] = ()  # applied to configs/augment.py manip
    trials: int = 3  # trials per task (per seed)
    tasks: tuple[str, ...] | None = None  # tabletop task selectors; None = all 12

    def as_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        for key in ("atomic_overrides", "vla_overrides", "augment_overrides"):
            d[key] = [[k, list(v) if isinstance(v, tuple) else v] for k, v in d[key]]
        d["tasks"] = None if self.tasks is None else list(self.tasks)
        return d


SCALES: dict[str, Scale] = {
    # The end-to-end test: checks the plumbing (every stage, both arms, the report), not CAST.
    "tiny": Scale(
        "tiny", episodes=4, val_episodes=1, image_size=32, atomic_steps=2,
        atomic_overrides=(("model.input_size", (32, 32)), ("model.image_size", (32, 32)), *TINY_ATOMIC_MODEL,
                          ("batch_size", 8), ("eval_interval", 0), ("data.eval_split", ""), ("save_interval", 2),
                          ("log_interval", 1), ("optimizer.warmup_steps", 0), ("data.shuffle_buffer", 100),
                          ("data.num_threads", 1), ("checkpoint.async_save", False)),
        vla_overrides=(("num_steps", 10), ("batch_size", 8), ("eval_interval", 10), ("eval.batch_size", 8),
                       ("eval.num_batches", 1), ("save_interval", 10), ("log_interval", 5),
                       ("optimizer.warmup_steps", 2), ("data.shuffle_buffer", 64), ("data.num_threads", 1),
                       ("model.vision.image_size", 32), ("model.vision.width", 32), ("model.vision.depth", 1),
                       ("model.vision.mlp_dim", 64), ("model.vision.num_heads", 2), ("model.text.width", 32),
                       ("model.text.depth", 1), ("model.text.mlp_dim", 64), ("model.text.num_heads", 2),
                       ("model.text.head_dim", 16)),
        augment_overrides=(("counterfactual_prefix", 4),),
        trials=1, tasks=("pick/block/clean", "pick/block/distractors", "put/block_in_bowl/clean",
                         "put/block_in_bowl/distractors")),
    # The CPU recipe (about 30 minutes on two busy cores): 60 + 6 demonstrations at 64 px, a 200-step atomic
    # policy at batch 32, manip:tabletop as configured (500 steps at batch 32 per arm), 3 trials on all 12 tasks.
    "cpu": Scale("cpu", episodes=60, val_episodes=6, image_size=64, atomic_steps=200,
                 atomic_overrides=(("batch_size", 32),), trials=3),
}


_log = runs.logger("manipulation")


def parse_args(argv: Sequence[str]) -> dict[str, Any]:
    return runs.parse_args(argv, scales=SCALES, default_scale="cpu", default_seeds=1,
                           parse_arms=lambda text: parse_arms(text, ARMS, DEFAULT, ()), arms_help="NAMES|default")


def settings_of(args: dict[str, Any]) -> dict[str, Any]:
    return runs.settings_of(FORMAT, args)


# --- the stages' configs --------------------------------------------------------------------------------------

def atomic_config(scale: Scale, root: Path, seed: int, cache_dir: Path) -> ml_collections.ConfigDict:
    """atomic:manip_tiny on this seed's demonstrations (their atomic episodes under root/atomic_data)."""
    from cast_jax.tasks.manip_atomic import TABLETOP_DATASET
    from configs import atomic

    c = atomic.get_config("manip_tiny")
    c.workdir, c.cache_dir, c.seed = str(root / ATOMIC), str(cache_dir), seed
    c.data.source, c.data.data_dir, c.data.name = "rlds", str(root / ATOMIC_DATA), TABLETOP_DATASET
    if not scale.val_episodes:
        c.data.eval_split, c.eval_interval = "", 0
    c.num_steps = scale.atomic_steps
    c.save_interval = min(c.save_interval, c.num_steps)
    c.eval_interval = min(c.eval_interval, c.num_steps)
    c.optimizer.warmup_steps = min(c.optimizer.warmup_steps, max(c.num_steps // 10, 1))
    return apply_overrides(c, scale.atomic_overrides, f"scale {scale.name}: atomic:manip_tiny")


def augment_config(scale: Scale, root: Path, atomic_workdir: str, seed: int) -> ml_collections.ConfigDict:
    from configs import augment

    c = augment.get_config("manip")
    c.src, c.out, c.seed, c.atomic_policy, c.name = str(root / DEMOS), str(root / AUGMENTED), seed, atomic_workdir, \
        CAST_DATASET
    c.progress = sys.stderr.isatty()
    return apply_overrides(c, scale.augment_overrides, f"scale {scale.name}: augment:manip")


def vla_config(scale: Scale, arm: str) -> ml_collections.ConfigDict:
    """The unlocked configs/manip.py tabletop variant of a trained arm, with the scale's overrides."""
    from cast_jax.train.config_loading import load_config

    return apply_overrides(load_config(f"manip:{VARIANT[arm]}"), scale.vla_overrides,
                           f"scale {scale.name}: manip:{VARIANT[arm]}")


def arm_config(scale: Scale, arm: str, root: Path, seed: int, cache_dir: Path) -> ml_collections.ConfigDict:
    c = vla_config(scale, arm)
    c.workdir, c.seed, c.cache_dir = str(root / arm), seed, str(cache_dir)
    folder = DEMOS if arm == "standard" else AUGMENTED
    c.data.data_dir = str(root / folder / "tfds")
    c.data.datasets = DEMO_DATASET if arm == "standard" else CAST_DATASET
    c.tokenizer.train_corpus = str(root / CORPUS)
    c.lock()
    return c


DATA_FIELDS = ("data.datasets", "data.standardize", "data.branch_weights")


def compute_differences(a: ml_collections.ConfigDict, b: ml_collections.ConfigDict) -> list[str]:
    """The dotted fields two arms' configs differ in, besides their data (DATA_FIELDS, data.data_dir) and workdir:
    [] when they train the same model for the same steps, batch and seed."""

    def flat(d: dict[str, Any], prefix: str = "") -> dict[str, Any]:
        out: dict[str, Any] = {}
        for k, v in d.items():
            out.update(flat(v, f"{prefix}{k}.") if isinstance(v, dict) else {f"{prefix}{k}": v})
        return out

    x, y = flat(a.to_dict()), flat(b.to_dict())
    skip = ("workdir", "data.data_dir")
    return sorted(k for k in set(x) | set(y)
                  if x.get(k) != y.get(k) and k not in skip and not k.startswith(DATA_FIELDS))


def write_corpus(root: Path) -> int:
    """root/instructions.txt: every demonstration's task and subtasks, then every kept counterfactual task (row
    order); both arms' tokenizer trains on it. Returns the line count."""
    labels = json.loads((root / DEMOS / "embodied_features.json").read_text())
    texts: list[str] = []
    for file_path in sorted(labels):
        for entry in labels[file_path].values():
            steps = entry["reasoning"]
            texts.append(steps["0"]["task"])
            texts += list(dict.fromkeys(steps[str(t)]["subtask"] for t in range(len(steps))))
    rows = root / AUGMENTED / "rows" / "actions.jsonl"
    texts += [r["task"] for r in map(json.loads, rows.read_text().splitlines()) if r["status"] == "kept"]
    tmp = root / (CORPUS + ".tmp")
    tmp.write_text("\n".join(texts) + "\n")
    tmp.replace(root / CORPUS)
    return len(texts)


def for_report(results: dict[str, Any]) -> dict[str, Any]:
    """A tabletop evaluation's results in the shape cast_jax.experiments.report pools: {"overall", "categories":
    {group: tally} for every group of GROUPS, "tasks": {name: {"category", "instruction", successes, trials}}}."""
    tasks = {name: {"category": f"{t['category']}/{'distractors' if t['distractors'] else 'clean'}",
                    "instruction": t["runs"][0]["instruction"], "successes": t["successes"], "trials": t["trials"]}
             for name, t in results["tasks"].items()}
    categories: dict[str, dict[str, int]] = {}
    for t in tasks.values():
        variant = t["category"].partition("/")[2]
        for group in (t["category"], variant):
            tally = categories.setdefault(group, {"successes": 0, "trials": 0})
            tally["successes"] += t["successes"]
            tally["trials"] += t["trials"]
    return {"overall": results["overall"], "categories": categories, "tasks": tasks}


def evaluate(arm: Arm, workdir: Path, out: Path, scale: Scale, trials: int, seed: int) -> dict[str, Any]:
    """The tabletop closed loop of one arm into out."""
    from cast_jax.tabletop.evaluation import run_evaluation
    from cast_jax.tabletop.tasks import select_tasks

    return run_evaluation(make_policy(arm, workdir), select_tasks(scale.tasks) if scale.tasks else None,
                          trials=trials, seed=seed, image_size=scale.image_size, policy_name=arm.name, out_dir=out)


def make_policy(arm: Arm, workdir: Path) -> Any:
    from cast_jax.policies.tabletop import VLAActFn
    from cast_jax.tabletop.policies import BUILTIN_POLICIES

    return VLAActFn.load(str(workdir)) if arm.trained else BUILTIN_POLICIES[arm.baseline]()


# --- one seed -------------------------------------------------------------------------------------------------

@dataclasses.dataclass
class SeedResults:
    evaluations: dict[str, dict[str, Any]] = dataclasses.field(default_factory=dict)  # run_evaluation's results
    diagnostics: dict[str, dict[str, float]] = dataclasses.field(default_factory=dict)  # trained arms' val metrics
    finished: bool = True  # False: a trainer stopped early (preemption); rerun to resume


def _demonstrations(scale: Scale, root: Path, seed: int) -> dict[str, Any]:
    from cast_jax.tabletop.dataset import write_dataset

    scratch = root / (DEMOS + ".partial")
    shutil.rmtree(scratch, ignore_errors=True)
    shutil.rmtree(root / DEMOS, ignore_errors=True)
    write_dataset(scratch, scale.episodes, val_episodes=scale.val_episodes, seed=seed, image_size=scale.image_size,
                  name=DEMO_DATASET, progress=sys.stderr.isatty())
    scratch.replace(root / DEMOS)
    return {"episodes": scale.episodes, "val_episodes": scale.val_episodes}


def _atomic(config: ml_collections.ConfigDict, root: Path, scale: Scale) -> dict[str, Any] | None:
    from cast_jax.data.config import DataSource
    from cast_jax.data.subtasks import write_atomic_dataset

    if not (root / ATOMIC_DATA).is_dir():
        scratch = root / (ATOMIC_DATA + ".partial")
        shutil.rmtree(scratch, ignore_errors=True)
        splits = ["train"] + (["val"] if scale.val_episodes else [])
        sources = [DataSource(name=DEMO_DATASET, data_dir=str(root / DEMOS / "tfds"), split=s, standardize="bridge")
                   for s in splits]
        write_atomic_dataset(sources, str(root / DEMOS / "embodied_features.json"), str(scratch), config.data.name,
                             tuple(v.strip() for v in config.data.levels.split(",")))
        scratch.replace(root / ATOMIC_DATA)
    return runs.train_to_end(config)


def _augment(config: ml_collections.ConfigDict, root: Path) -> dict[str, Any]:
    from cast_jax.augment import manip

    summary = manip.run(config)
    return {"episodes": summary["episodes"], "label_accuracy": summary["label_accuracy"],
            "stages": summary["stages"], "corpus_lines": write_corpus(root)}


def run_seed(args: dict[str, Any], seed: int, started: float) -> SeedResults:
    """Every stage of one seed, each skipped when it finished before."""
    scale, out = args["scale"], args["out"]
    root, cache = out / f"seed{seed}", out / "cache"
    stages = runs.Stages(root, seed, started, _log)
    chosen = [ARMS[a] for a in args["arms"]]
    trained = [a for a in chosen if a.trained]

    if trained:
        stages.run("demos", lambda: _demonstrations(scale, root, seed),
                   f"{scale.episodes} + {scale.val_episodes} demonstrations at {scale.image_size} px")
        atomic = atomic_config(scale, root, seed, cache)
        if stages.run("atomic", lambda: _atomic(atomic, root, scale),
                      f"atomic policy, {atomic.num_steps} steps in {atomic.workdir}") is None:
            return SeedResults(finished=False)
        augment = augment_config(scale, root, atomic.workdir, seed)
        stages.run("augment", lambda: _augment(augment, root), f"augment:manip into {augment.out}")
        configs = {a.name: arm_config(scale, a.name, root, seed, cache) for a in trained}
        if len(configs) == 2:
            differing = compute_differences(*configs.values())
            if differing:  # a config edit that gave one arm more compute or another model
                raise RuntimeError(f"the trained arms' configs differ beyond their data: {', '.join(differing)}")

    results = SeedResults()
    for arm in chosen:
        workdir = root / arm.name
        found, diagnostics = runs.run_arm(
            stages, arm.name, workdir, configs[arm.name] if arm.trained else None,
            lambda scratch, arm=arm, workdir=workdir: evaluate(arm, workdir, scratch, scale, args["trials"], seed))
        if found is None:
            results.finished = False
            return results
        results.evaluations[arm.name] = found
        if arm.trained:
            results.diagnostics[arm.name] = diagnostics
    return results


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(sys.argv[1:] if argv is None else argv)
    started = time.perf_counter()
    scale, out = args["scale"], args["out"]
    for arm in args["arms"]:
        if ARMS[arm].trained:
            vla_config(scale, arm)  # a scale whose overrides do not fit the variant fails here, before any work
    settings = settings_of(args)
    resuming = runs.open_folder(out, settings)
    _log(started, f"{'resuming' if resuming else 'starting'} the manipulation experiment in {out}: scale "
                  f"{scale.name}, seeds 0..{args['seeds'] - 1}, arms {', '.join(args['arms'])}, "
                  f"{args['trials']} trial(s) per task")

    evaluations: dict[str, dict[int, dict[str, Any]]] = {}
    diagnostics: dict[str, dict[int, dict[str, float]]] = {}
    stage_seconds: dict[int, dict[str, float]] = {}
    for seed in range(args["seeds"]):
        found = run_seed(args, seed, started)
        if not found.finished:
            _log(started, f"seed {seed}: a trainer stopped early (preemption notice); rerun the same command to "
                          "resume")
            return 1
        for arm, value in found.evaluations.items():
            evaluations.setdefault(arm, {})[seed] = for_report(value)
        for arm, value in found.diagnostics.items():
            diagnostics.setdefault(arm, {})[seed] = value
        stage_seconds[seed] = runs.Stages(out / f"seed{seed}", seed, started, _log).seconds()

    chosen = [a for a in ARMS if a in evaluations]
    results = report.summarize(
        settings, {a: evaluations[a] for a in chosen}, descriptions={a: ARMS[a].description for a in chosen},
        diagnostics=diagnostics, stages=stage_seconds, wall_seconds=round(time.perf_counter() - started, 1),
        groups=GROUPS, title=TITLE, meaning=MEANING, format=FORMAT, plot_title="tabletop manipulation")
    report.write(results, out)
    d = results["difference"]
    if d and "distractors" in d:
        _log(started, f"cast - standard with distractors: {100 * d['distractors']['difference']:+.1f} pts, 95% "
                      f"[{100 * d['distractors']['ci95'][0]:+.1f}, {100 * d['distractors']['ci95'][1]:+.1f}]")
    _log(started, f"done; {out / 'results.md'}, results.json, results.png")
    return 0


if __name__ == "__main__":
    sys.exit(cli.run(main))
