"""The diffusion atomic-policy task: pi_a(a_{t:t+H} | atomic command, o_t) trained on atomic segments.

Data: the VLA's input pipeline (cast_jax.data.pipeline.DataPipeline) over the original (hindsight)
episodes of a CAST-schema RLDS dataset, with one source per atomic command (`DataSource.atomic_command`):

* the pipeline labels each episode's frames from odometry (`cast_jax.augment.decompose.frame_labels`):
  frame t is a sample of its segment's command when the *source trajectory's* next H steps (which may run
  past the segment end, so a 3-step turn still gives 3 samples, where a window that must fit inside the
  segment gives none) fall in that command's band: the chunk is what the policy is asked to produce;
* the observation is the window of C frames t-C+1..t (context across segment starts); frames before the
  episode start are masked (`image_mask`), not skipped;
* the six sources have equal mixture weights: label balance, whatever the commands' frequencies;
* actions are per-step deltas in waypoint-spacing units (robot frame at t), mapped onto [-1, 1] by the
  training split's per-dimension min/max (`Normalization.MINMAX`: the sharpest turn stays reachable).

Statistics, shuffling, decoding, augmentation, the per-host split and the resumable stream position are
the pipeline's (cast_jax/tasks/pipeline_stream.py). Held-out batches are one ordered pass that takes
the commands in turn (balanced while every command lasts), without augmentation: every evaluation sees
the same batches.

Config fields used (configs/atomic.py): model.*, data.*, sampling.*, batch_size, eval.batch_size, seed,
cache_dir, workdir, checkpoint.keep, init_from.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import shutil
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
from etils import epath

from cast_jax.atomic_commands import ATOMIC_COMMANDS
from cast_jax.augment.decompose import chunk_band
from cast_jax.data.config import DataSource, FrameConfig, Normalization, PipelineConfig, TrajectoryConfig
from cast_jax.errors import ConfigError
from cast_jax.models import atomic as model_lib
from cast_jax.models import diffusion
from cast_jax.tasks.base import Batch, Metrics, Params, SumCount

SIM_DATASET = "cast_atomic_sim"
NORMALIZATION = Normalization.MINMAX


def build_sim_dataset(root: Path, *, num_trajectories: int, val_trajectories: int, seed: int,
                      image_size: int) -> Path:
    """Synthetic-world trajectories as CAST-schema RLDS under `root` (built once; returns the data_dir).

    train and val come from different seeds, hence different worlds: validation frames are held out.
    """
    from cast_jax.data import schema
    from cast_jax.sim import generate, load_trajectory
    from cast_jax.sim.constants import WAYPOINT_SPACING

    data_dir = root / "tfds"
    if (root / "done").is_file():
        return data_dir
    shutil.rmtree(root, ignore_errors=True)  # an interrupted build starts over
    splits: dict[str, list[schema.Episode]] = {}
    for split, count, split_seed in (("train", num_trajectories, seed), ("val", val_trajectories, seed + 1)):
        episodes = []
        for traj_dir in generate(root / "raw" / split, count, split_seed, image_size=image_size, progress=False):
            _, positions, yaws = load_trajectory(traj_dir)
            images = [(traj_dir / f"{i}.jpg").read_bytes() for i in range(len(yaws))]
            episodes.append(schema.hindsight_episode(
                f"{split}/{traj_dir.parent.name}/{traj_dir.name}", traj_dir.parent.name, images, positions, yaws, (),
                WAYPOINT_SPACING, file_path=str(traj_dir)))
        splits[split] = episodes
    schema.write_episodes(data_dir, SIM_DATASET, splits, description="cast_jax atomic policy: synthetic worlds")
    shutil.rmtree(root / "raw")
    (root / "done").write_text("ok\n")
    return data_dir


def pipeline_config(config: ml_collections.ConfigDict, model: model_lib.AtomicModelConfig, *, data_dir: str,
                    name: str, split: str, batch_size: int, augment: bool) -> PipelineConfig:
    """One source per atomic command (ATOMIC_COMMANDS order, equal weights, one statistics group)."""
    d = config.data
    sources = tuple(
        DataSource(name=name, data_dir=data_dir, split=split, branches=("hindsight",), stats_group=name,
                   label=f"{name}/{command}", waypoint_spacing=d.waypoint_spacing or None, atomic_command=command)
        for command in ATOMIC_COMMANDS)
    return PipelineConfig(
        sources=sources,
        trajectory=TrajectoryConfig(horizon=model.horizon, window=model.context, require_full_chunk=True),
        frames=FrameConfig(image_size=tuple(model.input_size), augment=augment, history_dropout=d.history_dropout),
        batch_size=batch_size,
        normalization=NORMALIZATION,
        clip_actions=True,
        shuffle_buffer=d.shuffle_buffer,
        episode_buffer=d.episode_buffer,
        num_threads=d.num_threads,
        seed=config.seed,
        statistics_dir=str(epath.Path(config.cache_dir).expanduser() / "statistics"),
    )


def model_batch(batch: dict[str, np.ndarray], model: model_lib.AtomicModelConfig) -> Batch:
    """A pipeline batch (no tokenizer) -> the atomic model's: image uint8 [B, C, h, w, 3], image_mask bool
    [B, C], command (ids [B] or bytes [B, L]), command_index int32 [B], actions float32 [B, H, 2] in [-1, 1]."""
    image = batch["image"]
    if image.ndim == 4:  # a one-frame window comes without its time axis
        image = image[:, None]
    mask = batch.get("image_mask")
    commands = [c.decode() if isinstance(c, bytes) else str(c) for c in batch["instruction"]]
    return {"image": image, "image_mask": np.ones(image.shape[:2], bool) if mask is None else mask.astype(bool),
            "command": model_lib.encode_commands(commands, model),
            "command_index": np.asarray([ATOMIC_COMMANDS.index(c) for c in commands], np.int32),
            "actions": batch["actions"].astype(np.float32)}


# --- the task -------------------------------------------------------------------------------------------


def model_config_from(config: ml_collections.ConfigDict) -> model_lib.AtomicModelConfig:
    try:
        return model_lib.AtomicModelConfig.from_dict(config.model.to_dict())
    except (TypeError, ValueError) as e:
        raise ConfigError(f"config.model: {e}") from e


class AtomicTask:
    """The atomic policy as a `Task`. Holds the dataset statistics once computed or restored (real state)."""

    def __init__(self, config: ml_collections.ConfigDict, metadata: dict[str, Any] | None = None):
        self.config = config
        if metadata is None:
            self.model_config = model_config_from(config)
            self.statistics: dict[str, Any] | None = None
            self.bounds: dict[str, list[float]] | None = None
        else:
            self.model_config = model_lib.AtomicModelConfig.from_dict(metadata["model"])
            self.statistics = metadata.get("statistics")
            self.bounds = metadata["action_bounds"]

    # -- data ------------------------------------------------------------------------------------------

    def data_dir(self) -> tuple[str, str]:
        """(data_dir, dataset name) of the configured source; the synthetic one is built on first use."""
        d = self.config.data
        if d.source == "rlds":
            if not d.data_dir or not d.name:
                raise ConfigError("config.data.source='rlds' needs --config.data.data_dir (a TFDS folder) and "
                                  "--config.data.name (a CAST-schema dataset in it)")
            return d.data_dir, d.name
        if d.source != "sim":
            raise ConfigError(f"config.data.source={d.source!r}: expected 'sim' or 'rlds'")
        spec = {"n": d.sim.num_trajectories, "val": d.sim.val_trajectories, "seed": d.sim.seed,
                "size": d.sim.image_size}
        key = hashlib.sha256(json.dumps(spec, sort_keys=True).encode()).hexdigest()[:12]
        root = Path(self.config.cache_dir).expanduser() / "atomic_sim" / key
        data_dir = build_sim_dataset(root, num_trajectories=d.sim.num_trajectories,
                                     val_trajectories=d.sim.val_trajectories, seed=d.sim.seed,
                                     image_size=d.sim.image_size)
        return str(data_dir), SIM_DATASET

    def pipeline(self, split: str, batch_size: int, *, seed: int, process_index: int = 0, process_count: int = 1,
                 train: bool = True, augment: bool = False, metadata: bool = False):
        """A DataPipeline of atomic samples (see the module docstring); `train=False`: one ordered pass,
        command after command. The training split's statistics are computed (or read) on first use."""
        from cast_jax.data.pipeline import DataPipeline

        if self.statistics is None and split != self.config.data.train_split:
            self.action_bounds()  # normalization comes from the training split only
        data_dir, name = self.data_dir()
        config = pipeline_config(self.config, self.model_config, data_dir=data_dir, name=name, split=split,
                                 batch_size=batch_size, augment=augment)
        config = dataclasses.replace(config, seed=seed)
        try:
            pipeline = DataPipeline(config, process_index=process_index, process_count=process_count, train=train,
                                    statistics=(self.statistics or {}).get("groups"), metadata=metadata)
        except (ValueError, FileNotFoundError) as e:  # bad records, missing datasets, splits or commands
            raise ConfigError(f"atomic data ({name!r} in {data_dir}, split {split!r}): {e}") from e
        if self.statistics is None:
            self.statistics = pipeline.statistics_json()
            center, scale = pipeline.normalization(0)
            self.bounds = {"center": np.asarray(center).tolist(), "scale": np.asarray(scale).tolist()}
        return pipeline

    def action_bounds(self) -> dict[str, list[float]]:
        """The [-1, 1] map of actions (raw = normalized * scale + center), from the training split, or stored."""
        if self.bounds is None:
            self.pipeline(self.config.data.train_split, 1, seed=self.config.seed)
        return self.bounds

    def _stream(self, split: str, batch_size: int, seed: int, process_index: int, process_count: int,
                train: bool):
        from cast_jax.tasks import pipeline_stream

        if batch_size % process_count:
            raise ConfigError(f"batch size {batch_size} does not divide over {process_count} hosts")
        c = self.config
        pipeline = self.pipeline(split, batch_size // process_count, seed=seed, process_index=process_index,
                                 process_count=process_count, train=train, augment=train and c.data.augment)
        state_dir = str(epath.Path(c.workdir) / "data_state") if train else None
        return pipeline_stream.PipelineStream(pipeline, state_dir, keep=c.checkpoint.keep,
                                              to_batch=lambda b: model_batch(b, self.model_config))

    # -- Task protocol -----------------------------------------------------------------------------------

    def train_stream(self, process_index: int, process_count: int):
        return self._stream(self.config.data.train_split, self.config.batch_size, self.config.seed, process_index,
                            process_count, train=True)

    def eval_stream(self, process_index: int, process_count: int):
        if not self.config.data.eval_split:
            return None
        return self._stream(self.config.data.eval_split, self.config.eval.batch_size, self.config.seed + 1_000_003,
                            process_index, process_count, train=False)

    def init_params(self, rng: jax.Array) -> Params:
        return model_lib.init_params(self.model_config, rng)

    def load_pretrained(self, params: Params) -> Params:
        if self.config.init_from:
            raise ConfigError("config.init_from: the atomic policy trains from scratch (no pretrained encoder)")
        return params

    def tokens_per_example(self) -> int:
        return self.model_config.context + 1  # frame tokens + the command token of the fusion transformer

    def metadata(self) -> dict[str, Any]:
        bounds = self.action_bounds()
        return {"model": self.model_config.to_dict(), "action_bounds": bounds, "statistics": self.statistics,
                "normalization": NORMALIZATION.value, "commands": list(ATOMIC_COMMANDS)}

    def loss(self, params: Params, batch: Batch, rng: jax.Array) -> tuple[jax.Array, Metrics]:
        per_sample = model_lib.denoising_loss(self.model_config, params, batch["image"], batch["command"],
                                              batch["actions"], rng, batch["image_mask"])
        return per_sample.mean(), {}

    def sampler(self) -> tuple[np.ndarray, float]:
        """(timesteps, eta) of the configured sampler (config.sampling.method: "ddpm" or "ddim")."""
        schedule = diffusion.squared_cosine_schedule(self.model_config.diffusion_steps)
        s = self.config.sampling
        if s.method == "ddpm":
            return diffusion.ddpm_timesteps(schedule)
        if s.method == "ddim":
            return diffusion.ddim_timesteps(schedule, s.ddim_steps, s.eta)
        raise ConfigError(f"config.sampling.method={s.method!r}: expected 'ddpm' or 'ddim'")

    def evaluate(self, params: Params, batch: Batch, rng: jax.Array) -> dict[str, SumCount]:
        """Sampled chunks vs the held-out targets: per-step error (waypoint units) and command following
        (the sampled chunk's band is its command), overall and per command."""
        b = batch["actions"].shape[0]
        keys = jax.random.split(rng, b)
        normalized = model_lib.sample_chunks(self.model_config, params, batch["image"], batch["command"], keys,
                                             *self.sampler(), batch["image_mask"])
        center, scale = jnp.asarray(self.bounds["center"]), jnp.asarray(self.bounds["scale"])
        sampled, target = normalized * scale + center, batch["actions"] * scale + center
        step_error = jnp.linalg.norm(sampled - target, axis=-1).mean(-1)  # [B]
        follows = (chunk_band(sampled) == batch["command_index"]).astype(jnp.float32)
        n = jnp.asarray(b, jnp.float32)
        out = {"chunk_error": (step_error.sum(), n), "follows_command": (follows.sum(), n)}
        for i, name in enumerate(ATOMIC_COMMANDS):
            w = (batch["command_index"] == i).astype(jnp.float32)
            out[f"follows/{name.replace(' ', '_')}"] = ((follows * w).sum(), w.sum())
        return out

    def make_policy(self, params: Params):
        from cast_jax.atomic_policy import AtomicPolicy

        return AtomicPolicy(self.model_config, params, self.bounds)
