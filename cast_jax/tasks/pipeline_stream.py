"""The input pipeline (cast_jax/data) as a trainer `DataStream`, and its build from a run's config.

Stream position: the tf.data iterator (shuffle buffers included) is written with tf.train.Checkpoint to
``<workdir>/data_state/process_<i>/batch_<n>`` when the trainer asks for the state, and the JSON state
names that file (relative to the folder, so a workdir can be moved or copied). The newest `keep` files
are kept (the checkpoint manager's keep-last count); a checkpoint kept for longer (keep_every) whose
stream file was pruned resumes with a fresh stream and says so.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from typing import Any

import ml_collections
from etils import epath

from cast_jax.data.config import DataSource, FrameConfig, Normalization, PipelineConfig, TrajectoryConfig
from cast_jax.data.pipeline import DataPipeline
from cast_jax.data.rlds import get_standardizer
from cast_jax.data.schema import BRANCH_NAMES, Branch
from cast_jax.errors import ConfigError
from cast_jax.tasks.base import Batch


def pipeline_config(config: ml_collections.ConfigDict, sources: Sequence[DataSource], *,
                    trajectory: TrajectoryConfig, frames: FrameConfig, normalization: Normalization,
                    batch_size: int, episode_buffer: int | None = None) -> PipelineConfig:
    """A PipelineConfig with the run-level fields every task shares: clipping, shuffle buffer, threads, seed
    and the statistics cache under config.cache_dir."""
    extra = {} if episode_buffer is None else {"episode_buffer": episode_buffer}
    return PipelineConfig(
        sources=tuple(sources),
        trajectory=trajectory,
        frames=frames,
        batch_size=batch_size,
        normalization=normalization,
        clip_actions=True,
        shuffle_buffer=config.data.shuffle_buffer,
        num_threads=config.data.num_threads,
        seed=config.seed,
        statistics_dir=str(epath.Path(config.cache_dir).expanduser() / "statistics"),
        **extra,
    )


def vla_pipeline_config(config: ml_collections.ConfigDict, *, split: str, batch_size: int, image_size: int,
                        horizon: int) -> PipelineConfig:
    """One source per (dataset, branch with weight > 0), in the order of the branch schema (hindsight,
    counterfactual, atomic), so `dataset_id`s are stable; all branches of a dataset share its statistics.

    `config.data.standardize` names the datasets' layout; one without CAST branches (Bridge) holds original
    episodes only, read as the hindsight branch."""
    d = config.data
    unknown = set(d.branch_weights) - set(BRANCH_NAMES)
    if unknown:
        raise ConfigError(f"config.data.branch_weights: unknown branches {sorted(unknown)}; expected {BRANCH_NAMES}")
    standardizer = get_standardizer(d.standardize, key="config.data.standardize")
    branches = BRANCH_NAMES if standardizer.branched else (Branch.HINDSIGHT.label,)
    absent = [b for b in BRANCH_NAMES if b not in branches and d.branch_weights.get(b, 0.0) > 0]
    if absent:
        raise ConfigError(f"config.data.standardize={d.standardize!r} reads episodes without CAST branches, but "
                          f"config.data.branch_weights gives {absent} a weight > 0: set them to 0")
    sources = []
    for name in [n.strip() for n in d.datasets.split(",") if n.strip()]:
        for branch in branches:
            weight = d.branch_weights.get(branch, 0.0)
            if weight > 0:
                sources.append(DataSource(name=name, data_dir=d.data_dir, split=split, standardize=d.standardize,
                                          branches=(branch,) if standardizer.branched else (), weight=weight,
                                          stats_group=name, label=f"{name}/{branch}",
                                          allow_short_episodes=branch == "atomic"))
    return pipeline_config(
        config, sources, trajectory=TrajectoryConfig(
            horizon=horizon, chunk_end=d.chunk_end,
            counterfactual_label_frames=d.get("counterfactual_label_frames")),
        frames=FrameConfig(image_size=(image_size, image_size), augment=d.augment and split == d.train_split),
        normalization=Normalization(d.normalization), batch_size=batch_size)


class PipelineStream:
    """A DataPipeline whose position survives restarts (see the module docstring).

    `to_batch` maps each pipeline batch to the task's batch (e.g. instructions to command ids); by default
    the pipeline's batch is the task's (a VLABatch).
    """

    def __init__(self, pipeline: DataPipeline, state_dir: str | None, keep: int,
                 to_batch: Callable[[Any], Batch] | None = None):
        self.pipeline = pipeline
        self.state_dir = epath.Path(state_dir) / f"process_{pipeline.process_index}" if state_dir else None
        self.keep = keep
        self.to_batch = to_batch or (lambda batch: batch)
        self._count = 0

    def __iter__(self) -> Iterator[Batch]:
        for batch in self.pipeline:
            self._count += 1
            yield self.to_batch(batch)

    def get_state(self) -> dict[str, Any]:
        if self.state_dir is None:
            raise ValueError("this stream was built without a state folder; it cannot be resumed")
        self.state_dir.mkdir(parents=True, exist_ok=True)
        name = f"batch_{self._count}"
        self.pipeline.save_state(str(self.state_dir / name))
        self._prune()
        return {"batches": self._count, "tf_checkpoint": name}  # relative: the workdir may move

    def set_state(self, state: dict[str, Any]) -> None:
        if self.state_dir is None:
            raise ValueError("this stream was built without a state folder; it cannot be resumed")
        path = str(self.state_dir / state["tf_checkpoint"])
        if not epath.Path(path + ".index").exists():
            print(f"data stream state {path} was pruned; this host's stream starts afresh", flush=True)
            return
        self.pipeline.restore_state(path)
        self._count = int(state["batches"])

    def _prune(self) -> None:
        files = sorted(self.state_dir.glob("batch_*.index"), key=lambda p: int(p.name[len("batch_"):-len(".index")]))
        for index in files[:-self.keep]:
            prefix = index.name[: -len(".index")]
            for f in self.state_dir.glob(prefix + "*"):
                f.unlink()
