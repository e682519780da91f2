"""The privileged planner's demonstrations of the benchmark's own tasks, in worlds apart from the benchmark's.

    python -m cast_jax.sim.demonstrations --out=DIR [--worlds=40] [--seed=0] [--image_size=64] [--starts=1]
        [--tasks=office,referential,...]

writes the RLDS dataset ``DIR/tfds/sim_demos/1.0.0`` (CAST schema, hindsight branch). For every world index and
every selected task template (all 27 by default), the task is built in a world of its kind seeded apart from the
benchmark's (`tasks.build_task_in_world`), the planner (`OraclePolicy`) drives it closed loop through the
benchmark's own controller from `--starts` of the benchmark's start states, and each successful rollout becomes
one episode: its rendered frames, its poses at 4 Hz and the task's instruction. Every 10th world (the last one
when there are fewer than 10) is a validation world. ``DIR/instructions.txt`` lists the instructions (a tokenizer
corpus).

This is the upper bound of a training recipe, not CAST: a VLA trained on it alone sees the benchmark's
instructions, start states and kinds of world, with labels that are exactly right. What the same model scores
after the same steps bounds what any labelling of the explorer's unlabeled data can give it (the steerability
experiment's `planner_demos` arm): when that bound is low, the model, its steps or its decoding limit the recipe,
not the labels.
"""

from __future__ import annotations

import argparse
import sys
import zlib
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from tqdm import tqdm

from cast_jax import cli
from cast_jax.data import schema
from cast_jax.errors import InputError
from cast_jax.outputs import check_fresh, staged
from cast_jax.sim.constants import ACTION_HORIZON, WAYPOINT_SPACING
from cast_jax.sim.evaluation import run_trial, start_poses
from cast_jax.sim.policies import OraclePolicy
from cast_jax.sim.render import Renderer
from cast_jax.sim.tasks import build_task_in_world, select_tasks

DATASET = "sim_demos"
CORPUS = "instructions.txt"  # beside tfds/: the instructions, one per line
VAL_EVERY = 10  # every 10th world is a validation world
STREAM = 13  # the seed stream of these worlds, apart from the benchmark's, the generated data's and grounding's


class DemonstrationsError(InputError, ValueError):
    """An argument that cannot make the dataset."""


def world_seed(seed: int, index: int, task: str) -> int:
    """The world seed of `task`'s world number `index` (stable across runs and platforms)."""
    state = np.random.SeedSequence([int(seed), int(index), zlib.crc32(task.encode()), STREAM]).generate_state(1)
    return int(state[0])


def task_episodes(task_name: str, index: int, seed: int, image_size: int, starts: int) -> list[schema.Episode]:
    """The planner's successful rollouts of `task_name` in its world number `index`, one per start state.

    A rollout ends where the benchmark's would (the robot has stood still for a moment, or the step budget); one
    shorter than a chunk holds no whole action target and is left out, like a failed one (the planner fails
    about 1 in 200).
    """
    task = build_task_in_world(task_name, world_seed(seed, index, task_name))
    renderer = Renderer(task.world, image_size)
    out = []
    for i, start in enumerate(start_poses(task, starts, seed)):
        trial = run_trial(OraclePolicy(), task, start, seed=task.world.seed + i, renderer=renderer)
        if not trial.success or len(trial.poses) <= ACTION_HORIZON:
            continue
        images = [schema.encode_image(frame) for frame in renderer.render_many(trial.poses)]
        out.append(schema.hindsight_episode(f"{task_name}/{index}/{i}", DATASET, images, trial.poses[:, :2],
                                            trial.poses[:, 2], [task.instruction], WAYPOINT_SPACING))
    return out


def is_val(index: int, worlds: int) -> bool:
    return index % VAL_EVERY == VAL_EVERY - 1 or (worlds < VAL_EVERY and index == worlds - 1)


def write(out: str | Path, worlds: int, seed: int = 0, image_size: int = 64, starts: int = 1,
          tasks: Sequence[str] | None = None, progress: bool = True) -> dict[str, int]:
    """Writes `out/tfds/sim_demos/1.0.0` and `out/instructions.txt` from `worlds` worlds per selected task
    (`tasks`: selectors as the benchmark takes them, None = all 27); returns the episode count per split."""
    problems = [f"{name} must be >= {low}, got {value}" for name, value, low in
                (("worlds", worlds, 2), ("seed", seed, 0), ("image_size", image_size, 8), ("starts", starts, 1))
                if value < low]
    try:
        names = select_tasks(tasks)
    except ValueError as e:
        problems.append(str(e))
    if problems:
        raise DemonstrationsError("; ".join(problems))
    label = f"--out={out}"
    check_fresh(out, label)  # before the minutes of driving
    splits: dict[str, list[schema.Episode]] = {"train": [], "val": []}
    with tqdm(total=worlds * len(names), desc="planner demonstrations", unit="rollout", disable=not progress) as bar:
        for index in range(worlds):
            for name in names:
                splits["val" if is_val(index, worlds) else "train"] += task_episodes(name, index, seed, image_size,
                                                                                     starts)
                bar.update(1)
    empty = [split for split, episodes in splits.items() if not episodes]
    if empty:
        raise DemonstrationsError(f"no successful rollout in the {' and '.join(empty)} worlds; use more --worlds")
    with staged(out, label) as scratch:
        schema.write_episodes(scratch / "tfds", DATASET, splits,
                              description="The privileged planner driving the steerability benchmark's tasks.")
        schema.write_instruction_corpus(scratch / CORPUS, splits)
    return {split: len(episodes) for split, episodes in splits.items()}


def main(argv: list[str] | None = None) -> dict[str, int]:
    parser = argparse.ArgumentParser(prog="python -m cast_jax.sim.demonstrations", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", required=True, help="a new (or empty) folder")
    parser.add_argument("--worlds", type=int, default=40, help="worlds per task")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--image_size", type=int, default=64)
    parser.add_argument("--starts", type=int, default=1, help="rollouts per task and world (benchmark start states)")
    parser.add_argument("--tasks", default=None, help="comma-separated task names, world kinds or categories")
    args = parser.parse_args(argv)
    tasks = None if args.tasks is None else [t for t in args.tasks.split(",") if t.strip()]
    counts = write(args.out, args.worlds, args.seed, args.image_size, args.starts, tasks)
    print(f"{DATASET}: {counts['train']} train and {counts['val']} val episodes in {Path(args.out) / 'tfds'}")
    return counts


if __name__ == "__main__":
    sys.exit(cli.run(main))
