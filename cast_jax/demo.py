"""The end-to-end demo, CAST on the synthetic world: explore -> atomic policy -> augment -> VLA -> benchmark.

    python -m cast_jax.demo [--workdir=runs/nav_demo] [--trials=2] [--config.FIELD=VALUE ...]

1. The scripted explorer drives `demo.num_trajectories` trajectories in generated worlds: unlabeled frames
   and odometry in the GNM layout, like a real robot's logs (plus the scene each was driven in).
2. A small diffusion atomic policy (`atomic:demo`) learns the six atomic commands from those same
   trajectories (their atomic segments, labeled from odometry).
3. `cast_jax.augment` (`augment:<demo.augment>`, the oracle VLM reading the scenes) labels the trajectories
   in hindsight, proposes counterfactual instructions at the decision points and draws their actions
   from the atomic policy: one CAST RLDS dataset (with its report.md).
4. `nav:demo` (the `--config.` overrides apply to it) trains on that dataset in --workdir.
5. The closed-loop steerability benchmark scores the trained VLA on 27 held-out tasks.

Each step is cached under `<cache_dir>/demo/<data key>` (1-3) or resumed in the workdir (4): a rerun redoes
nothing that finished, and a killed one continues where it stopped.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Sequence
from pathlib import Path

import ml_collections

from cast_jax import cli
from cast_jax.train.config_loading import config_from_args, split_config_args

GENERATED = "generated"  # the explorer's trajectories, GNM layout
ATOMIC = "atomic"  # the atomic policy's workdir
AUGMENTED = "augmented"  # the augmentation run's folder
DATASET = "sim_cast"  # the CAST dataset's name under <augmented>/tfds
EXPLORED = "sim_explored"  # the unlabeled trajectories as RLDS, under <generated>/tfds
ATOMIC_VAL_EVERY = 10  # every 10th trajectory is held out of the atomic policy's training
# Part of every cache key: bump it whenever the world, the explorer or the augmentation changes what steps 1-3
# produce, so that no run trains on data cached by older code.
DATA_VERSION = 7


def _log(started: float, message: str) -> None:
    print(f"[demo {time.perf_counter() - started:4.0f} s] {message}", flush=True)


def data_root(config: ml_collections.ConfigDict) -> Path:
    """The cache folder of this data: another trajectory count, seed, image size, atomic-policy training or
    augmentation variant is another folder."""
    d = config.demo
    key = f"v{DATA_VERSION}_n{d.num_trajectories}_s{config.seed}_px{d.image_size}_a{d.atomic_steps}_{d.augment}"
    return Path(config.cache_dir).expanduser() / "demo" / key


def explore(root: Path, config: ml_collections.ConfigDict) -> Path:
    """Step 1, once: the generated trajectories under root/generated/data (GNM layout, what the augmentation
    reads) and as the unlabeled RLDS dataset root/generated/tfds/EXPLORED (what the atomic policy trains on)."""
    from cast_jax.data import schema
    from cast_jax.sim import generate
    from cast_jax.sim.dataset import GeneratedTrajectory, build_once

    folder = root / GENERATED

    def build() -> None:
        dirs = generate(folder / "data", config.demo.num_trajectories, config.seed, image_size=config.demo.image_size,
                        workers=0)
        splits: dict[str, list[schema.Episode]] = {"train": [], "val": []}
        for i, traj in enumerate(map(GeneratedTrajectory.from_dir, dirs)):
            splits["val" if i % ATOMIC_VAL_EVERY == ATOMIC_VAL_EVERY - 1 else "train"].append(traj.episode(traj.id))
        schema.write_episodes(folder / "tfds", EXPLORED, {k: v for k, v in splits.items() if v},
                              description="cast_jax demo: explorer trajectories")

    build_once(folder, build)
    return folder / "data"


def atomic_config(root: Path, config: ml_collections.ConfigDict) -> ml_collections.ConfigDict:
    from configs import atomic

    c = atomic.get_config("demo")
    c.workdir, c.cache_dir, c.seed = str(root / ATOMIC), config.cache_dir, config.seed
    c.data.source, c.data.data_dir, c.data.name = "rlds", str(root / GENERATED / "tfds"), EXPLORED
    if config.demo.num_trajectories < ATOMIC_VAL_EVERY:
        c.data.eval_split, c.eval_interval = "", 0  # too few trajectories to hold any out
    c.num_steps = config.demo.atomic_steps
    c.save_interval = min(c.save_interval, c.num_steps)
    c.eval_interval = min(c.eval_interval, c.num_steps)
    c.optimizer.warmup_steps = min(c.optimizer.warmup_steps, max(c.num_steps // 10, 1))
    return c


def augment_config(root: Path, src: Path, atomic_workdir: str, config: ml_collections.ConfigDict
                   ) -> ml_collections.ConfigDict:
    from configs import augment

    c = augment.get_config(config.demo.augment)
    c.src, c.out, c.name, c.seed = str(src), str(root / AUGMENTED), DATASET, config.seed
    c.atomic_policy = atomic_workdir
    return c


def prepare_data(config: ml_collections.ConfigDict, started: float) -> tuple[Path, Path]:
    """Steps 1-3: returns (the CAST dataset's TFDS data_dir, its instruction corpus file)."""
    from cast_jax.augment import pipeline
    from cast_jax.augment.corpus import instruction_corpus
    from cast_jax.train import loop

    root = data_root(config)
    src = explore(root, config)
    _log(started, f"{config.demo.num_trajectories} explorer trajectories in {src}")
    atomic = atomic_config(root, config)
    loop.train(atomic)
    _log(started, f"atomic policy trained ({atomic.num_steps} steps) in {atomic.workdir}")
    augment = augment_config(root, src, atomic.workdir, config)
    summary = pipeline.run(augment)
    episodes = ", ".join(f"{k} {v}" for k, v in summary["episodes"].items())
    _log(started, f"augmented with the oracle: {episodes}; report {augment.out}/report.md")
    corpus = root / "instructions.txt"
    if not corpus.is_file():
        tmp = corpus.with_suffix(".tmp")
        tmp.write_text("\n".join(instruction_corpus(augment.out)) + "\n")
        tmp.replace(corpus)
    return Path(augment.out) / "tfds", corpus


def main(argv: Sequence[str] | None = None) -> int:
    spec, overrides, rest = split_config_args(sys.argv[1:] if argv is None else argv)
    workdir, trials = "runs/nav_demo", 2
    for arg in rest:
        key, _, value = arg.partition("=")
        if key == "--workdir":
            workdir = value
        elif key == "--trials":
            if not value.isdecimal() or int(value) < 1:
                raise cli.UsageError(f"--trials={value}: expected a positive number of trials per task")
            trials = int(value)
        else:
            raise cli.UsageError(f"unknown argument {arg!r} (expected --workdir=, --trials=, --config.FIELD=)")
    started = time.perf_counter()
    config = config_from_args(spec or "nav:demo", [("workdir", workdir), *overrides])
    from cast_jax.train import loop

    data_dir, corpus = prepare_data(config, started)
    config.unlock()
    config.data.data_dir, config.data.datasets, config.tokenizer.train_corpus = str(data_dir), DATASET, str(corpus)
    config.lock()
    _log(started, f"training {config.num_steps} steps of {spec or 'nav:demo'} in {workdir}")
    loop.train(config)
    _log(started, "trained; closed-loop evaluation")

    from cast_jax import policies
    from cast_jax.sim import run_evaluation
    from cast_jax.sim.report import text_table

    policy = policies.load(workdir)
    out = Path(workdir) / "eval"
    n = 0
    while (out / f"run{n}").exists():
        n += 1
    results = run_evaluation(policy.act, out / f"run{n}", trials=trials, seed=config.seed,
                             image_size=config.demo.image_size, policy_name=f"{spec or 'nav:demo'} ({workdir})")
    print(text_table(results))
    print("success = the task's detector fired (reached / beside / along) without touching anything else, within "
          "the step budget. For scale (seed 0, 5 trials per task): the privileged planner scores 100%, driving "
          "straight ahead (`forward`) 1%, random chunks 1%.")
    _log(started, f"done; results in {out / f'run{n}'}")
    return 0


if __name__ == "__main__":
    sys.exit(cli.run(main))
