"""Stage 7: the finished rows as a CAST-schema RLDS dataset, ``<out>/tfds/<name>/1.0.0``.

The dataset is written into a scratch folder and renamed into place, so ``<out>/tfds`` exists only
complete; a rerun finds it and writes nothing. Its bytes depend on the rows alone, not on the process that
writes them (a resumed run's dataset is an uninterrupted run's).
"""

from __future__ import annotations

import collections
import hashlib
import json
import shutil
from collections.abc import Callable

import ml_collections
import numpy as np

from cast_jax.augment.stages import Context, window_key
from cast_jax.data import schema
from cast_jax.data.mirror import mirror_episode

TFDS_DIR = "tfds"
SCRATCH_DIR = ".tfds.partial"
COUNTS_FILE = "episodes.json"  # episode counts per split and branch, beside the dataset folder


def val_trajectories(ids: list[str], seed: int, val_fraction: float) -> set[str]:
    """The trajectories of the val split: the first round(fraction * n) (at least one when the fraction is
    positive and there are two or more) in an order seeded by `seed`, so the split is by trajectory."""
    if val_fraction <= 0 or len(ids) < 2:
        return set()
    order = sorted(ids, key=lambda i: hashlib.sha256(f"{seed}:{i}".encode()).digest())
    return set(order[: min(len(ids) - 1, max(1, round(val_fraction * len(ids))))])


def counterfactual_start(config: ml_collections.ConfigDict, window: tuple[int, int], branch_frame: int) -> int:
    """The first observed frame of a counterfactual episode: the window's start, or `counterfactual_prefix`
    frames before the branch (never before the window)."""
    prefix = config.counterfactual_prefix
    return window[0] if prefix < 0 else max(window[0], branch_frame - prefix)


def episodes(ctx: Context) -> dict[str, list[schema.Episode]]:
    """{trajectory id: its hindsight, counterfactual and atomic episodes}, in row order (then, with
    `mirror_episodes`, their mirror images: cast_jax.data.mirror)."""
    config: ml_collections.ConfigDict = ctx.config
    sources = {traj_id: traj.episode() for traj_id, traj in ctx.trajectories.items()}
    out: dict[str, list[schema.Episode]] = {traj_id: [] for traj_id in sources}
    for row in ctx.logs["filter"].rows():
        if row["status"] == "kept" and row["trajectory"] in sources:
            source = sources[row["trajectory"]]
            start, end = row["start"], row["end"]
            sl, tail = slice(start, end + 1), slice(end + 1, end + 1 + config.future_steps)
            out[row["trajectory"]].append(schema.hindsight_episode(
                f"{row['key']}/hindsight", source.dataset_name, source.images[sl], source.positions[sl],
                source.yaws[sl], row["kept"], source.waypoint_spacing, file_path=source.file_path,
                source_episode_id=source.episode_id, source_start=start, future_positions=source.positions[tail],
                future_yaws=source.yaws[tail]))
    for row in ctx.logs["actions"].rows():
        if row["status"] == "kept" and row["trajectory"] in sources:
            window_start, window_end = row["window"]
            b = row["frame"]
            start = counterfactual_start(config, (window_start, window_end), b)
            poses = np.asarray(row["poses"], np.float64)  # [H+1, 3]
            out[row["trajectory"]].append(schema.counterfactual_episode(
                sources[row["trajectory"]], start=start, branch_frame=b, counterfactual_positions=poses[:, :2],
                counterfactual_yaws=poses[:, 2], instruction=row["instruction"], atomic_command=row["command"],
                counterfactual_index=row["index"],
                episode_id=f"{window_key(row['trajectory'], window_start, window_end)}/cf{b}-{row['index']}"))
    for traj_id, segments in ctx.segments.items():
        for s in segments:
            out[traj_id].append(schema.atomic_episode(sources[traj_id], start=s.start, end=s.end,
                                                      command=s.command.value, future=config.future_steps))
    if config.mirror_episodes:  # each episode's mirror image follows the originals, in the same split
        out = {traj_id: eps + [mirror_episode(e) for e in eps] for traj_id, eps in out.items()}
    return out


def write(ctx: Context) -> dict[str, int]:
    """Writes the dataset unless it is already there; returns its episode counts per split and branch."""
    return write_dataset(ctx, lambda: episodes(ctx), description="CAST augmentation (cast_jax.augment): hindsight, "
                         "counterfactual and atomic episodes.")


def write_dataset(ctx: Context, make_episodes: Callable[[], dict[str, list[schema.Episode]]], *, description: str,
                  val: set[str] | None = None, **schema_kwargs) -> dict[str, int]:
    """``<out>/tfds/<name>/1.0.0`` from `make_episodes()` ({trajectory: episodes}, called only when the dataset is
    not there yet), split by trajectory: the trajectories in `val`, else `val_trajectories`' share; its episode
    counts per split and branch. `schema_kwargs` go to `schema.write_episodes` (e.g. `action_dim`)."""
    final, scratch = ctx.out / TFDS_DIR, ctx.out / SCRATCH_DIR
    if final.exists():
        return json.loads((final / COUNTS_FILE).read_text())
    if scratch.exists():  # left by an interrupted write of this run
        shutil.rmtree(scratch)
    by_trajectory = make_episodes()
    if val is None:
        val = val_trajectories(sorted(by_trajectory), ctx.config.seed, ctx.config.val_fraction)
    splits = {"train": [e for t, eps in by_trajectory.items() if t not in val for e in eps],
              "val": [e for t, eps in by_trajectory.items() if t in val for e in eps]}
    schema.write_episodes(scratch, ctx.config.name, {k: v for k, v in splits.items() if v},
                          description=description, **schema_kwargs)
    counts = {split: len(eps) for split, eps in splits.items()}
    counts.update(collections.Counter(e.branch.label for eps in splits.values() for e in eps))
    counts = dict(sorted(counts.items()))  # the order a rerun reads back from the file
    (scratch / COUNTS_FILE).write_text(json.dumps(counts, indent=2) + "\n")
    scratch.rename(final)
    return counts
