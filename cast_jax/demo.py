"""The end-to-end demo: synthetic world -> oracle CAST labels -> RLDS -> VLA training -> closed-loop table.

    python -m cast_jax.demo [--workdir=runs/nav_demo] [--trials=2] [--config.FIELD=VALUE ...]

On first use it generates trajectories in the synthetic worlds into the cache folder, labels them with the
oracle labeler (hindsight instructions for windows of each trajectory, counterfactual instructions and
motions at their decision points) and writes them as one CAST-schema RLDS dataset. It then trains
`nav:demo` (resuming if the workdir holds a run), and runs the closed-loop steerability benchmark on the
trained policy. Rerunning reuses the dataset and the trained run.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from tqdm import tqdm

from cast_jax import cli
from cast_jax.data import schema
from cast_jax.sim.dataset import GeneratedTrajectory, build_once
from cast_jax.train.config_loading import config_from_args, split_config_args

DATASET = "sim_cast"
WINDOW = 24  # frames per hindsight-labeled window
STRIDE = 8  # window starts (and decision points) every STRIDE frames
VAL_EVERY = 10  # every 10th trajectory is held out


def _trajectory_episodes(trajectory: GeneratedTrajectory) -> tuple[list[schema.Episode], list[str]]:
    """Hindsight windows and their counterfactual branches for one generated trajectory."""
    from cast_jax.sim import OracleLabeler
    from cast_jax.sim.constants import ACTION_HORIZON, WAYPOINT_SPACING
    from cast_jax.sim.labeler import primitive_path

    positions, yaws = trajectory.positions, trajectory.yaws
    labeler = OracleLabeler(trajectory.scene, positions, yaws)
    episodes, texts = [], []
    for start in range(0, len(yaws) - WINDOW, STRIDE):
        end = start + WINDOW
        labels = labeler.hindsight(start, end)
        window = trajectory.episode(f"{trajectory.id}/{start}", labels, window=(start, end))
        if labels:
            episodes.append(window)
            texts += labels
        branch = STRIDE  # the decision point inside this window
        for k, cf in enumerate(labeler.counterfactuals(start + branch)):
            path = primitive_path(labeler.pose(start + branch), cf.command, WAYPOINT_SPACING, ACTION_HORIZON)
            episodes.append(schema.counterfactual_episode(
                window, start=branch - STRIDE // 2, branch_frame=branch,
                counterfactual_positions=np.concatenate([positions[start + branch][None], path]),
                instruction=cf.instruction, atomic_command=cf.command.value, counterfactual_index=k))
            texts.append(cf.instruction)
    return episodes, texts


def build_dataset(root: Path, num_trajectories: int, seed: int, image_size: int) -> tuple[Path, Path]:
    """Generates and labels the demo data once; returns (TFDS data_dir, instruction corpus file)."""
    from cast_jax.sim import generate

    data_dir, corpus = root / "tfds", root / "instructions.txt"

    def build() -> None:
        dirs = generate(root / "raw", num_trajectories, seed, image_size=image_size)
        splits: dict[str, list[schema.Episode]] = {"train": [], "val": []}
        texts: list[str] = []
        for i, traj_dir in enumerate(tqdm(dirs, desc="labeling trajectories")):
            episodes, labels = _trajectory_episodes(GeneratedTrajectory.from_dir(traj_dir))
            splits["val" if i % VAL_EVERY == 0 else "train"] += episodes
            texts += labels
        schema.write_episodes(data_dir, DATASET, splits, description="cast_jax demo: oracle-labeled synthetic worlds")
        corpus.write_text("\n".join(texts) + "\n")
        counts = {k: len(v) for k, v in splits.items()}
        print(f"demo dataset: {counts} episodes, {len(set(texts))} distinct instructions -> {data_dir}", flush=True)

    build_once(root, build)
    return data_dir, corpus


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

    root = Path(config.cache_dir).expanduser() / "demo" / DATASET
    data_dir, corpus = build_dataset(root, config.demo.num_trajectories, config.seed, config.demo.image_size)
    config.unlock()
    config.data.data_dir, config.tokenizer.train_corpus = str(data_dir), str(corpus)
    config.lock()
    print(f"[demo] data ready after {time.perf_counter() - started:.0f} s; training {config.num_steps} steps "
          f"in {workdir}", flush=True)
    loop.train(config)
    print(f"[demo] trained after {time.perf_counter() - started:.0f} s; closed-loop evaluation", flush=True)

    from cast_jax import policies
    from cast_jax.sim import run_evaluation
    from cast_jax.sim.report import text_table

    policy = policies.load(workdir)
    out = Path(workdir) / "eval"
    n = 0
    while (out / f"run{n}").exists():
        n += 1
    results = run_evaluation(policy.act, out / f"run{n}", trials=trials, seed=config.seed,
                             image_size=config.demo.image_size, policy_name=f"nav:demo ({workdir})")
    print(text_table(results))
    print(f"[demo] done in {time.perf_counter() - started:.0f} s; results in {out / f'run{n}'}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(cli.run(main))
