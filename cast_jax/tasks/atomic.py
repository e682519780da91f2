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
from cast_jax.data.normalization import ActionNormalization, maps_from_json, maps_to_json
from cast_jax.errors import ConfigError
from cast_jax.models import atomic as model_lib
from cast_jax.models import diffusion
from cast_jax.policies import atomic as atomic_policy
from cast_jax.sim.dataset import build_trajectory_dataset
from cast_jax.tasks import pipeline_stream
from cast_jax.tasks.base import Metrics, Params, SumCount

SIM_DATASET = "cast_atomic_sim"
NORMALIZATION = Normalization.MINMAX


def atomic_pipeline_config(config: ml_collections.ConfigDict, model: model_lib.AtomicModelConfig, *, data_dir: str,
                           name: str, split: str, batch_size: int, augment: bool) -> PipelineConfig:
    """One source per atomic command (ATOMIC_COMMANDS order, equal weights, one statistics group)."""
    d = config.data
    sources = [
        DataSource(name=name, data_dir=data_dir, split=split, branches=("hindsight",), stats_group=name,
                   label=f"{name}/{command}", waypoint_spacing=d.waypoint_spacing or None, atomic_command=command)
        for command in ATOMIC_COMMANDS]
    return pipeline_stream.pipeline_config(
        config, sources,
        trajectory=TrajectoryConfig(horizon=model.horizon, window=model.context, require_full_chunk=True),
        frames=FrameConfig(image_size=tuple(model.input_size), augment=augment, history_dropout=d.history_dropout),
        normalization=NORMALIZATION, batch_size=batch_size, episode_buffer=d.episode_buffer)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class AtomicBatch:
    """The atomic model's batch: image uint8 [B, C, h, w, 3], image_mask bool [B, C], command (ids int32 [B] or
    bytes uint8 [B, L]), command_index int32 [B] (into ATOMIC_COMMANDS), actions float32 [B, H, 2] in [-1, 1]."""

    image: np.ndarray
    image_mask: np.ndarray
    command: np.ndarray
    command_index: np.ndarray
    actions: np.ndarray

    @classmethod
    def from_pipeline(cls, batch: dict[str, np.ndarray], model: model_lib.AtomicModelConfig) -> AtomicBatch:
        """The one constructor: a pipeline frame batch (no tokenizer; instructions are atomic commands)."""
        image = batch["image"]
        if image.ndim == 4:  # a one-frame window comes without its time axis
            image = image[:, None]
        mask = batch.get("image_mask")
        commands = [c.decode() if isinstance(c, bytes) else str(c) for c in batch["instruction"]]
        return cls(image=image, image_mask=np.ones(image.shape[:2], bool) if mask is None else mask.astype(bool),
                   command=model_lib.encode_commands(commands, model),
                   command_index=np.asarray([ATOMIC_COMMANDS.index(c) for c in commands], np.int32),
                   actions=batch["actions"].astype(np.float32))

    @classmethod
    def fake(cls, model: model_lib.AtomicModelConfig, batch_size: int = 6, seed: int = 0) -> AtomicBatch:
        """Random frames and actions, the commands in turn (tests)."""
        rng = np.random.default_rng(seed)
        image = rng.integers(0, 256, (batch_size, model.context, *model.input_size, 3), dtype=np.uint8)
        commands = [ATOMIC_COMMANDS[i % len(ATOMIC_COMMANDS)] for i in range(batch_size)]
        actions = rng.uniform(-1, 1, (batch_size, model.horizon, model.action_dim)).astype(np.float32)
        return cls.from_pipeline({"image": image, "instruction": np.asarray(commands, object), "actions": actions},
                                 model)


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
            self._normalizations: dict[str, ActionNormalization] | None = None
        else:
            self.model_config = model_lib.AtomicModelConfig.from_dict(metadata["model"])
            self.statistics = metadata.get("statistics")
            self._normalizations = maps_from_json(metadata["action_normalization"])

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
        data_dir = build_trajectory_dataset(root, SIM_DATASET, num_trajectories=d.sim.num_trajectories,
                                            val_trajectories=d.sim.val_trajectories, seed=d.sim.seed,
                                            image_size=d.sim.image_size,
                                            description="cast_jax atomic policy: synthetic worlds")
        return str(data_dir), SIM_DATASET

    data_kind = "atomic data"  # what a data error names

    def pipeline_config(self, *, data_dir: str, name: str, split: str, batch_size: int, augment: bool):
        """The input pipeline's config for one split of this task's data (subclasses read other layouts)."""
        return atomic_pipeline_config(self.config, self.model_config, data_dir=data_dir, name=name, split=split,
                                      batch_size=batch_size, augment=augment)

    def pipeline(self, split: str, batch_size: int, *, seed: int, process_index: int = 0, process_count: int = 1,
                 train: bool = True, augment: bool = False, metadata: bool = False):
        """A DataPipeline of atomic samples (see the module docstring); `train=False`: one ordered pass,
        command after command. The training split's statistics are computed (or read) on first use."""
        from cast_jax.data.pipeline import DataPipeline

        if self.statistics is None and split != self.config.data.train_split:
            self.normalization()  # normalization comes from the training split only
        data_dir, name = self.data_dir()
        config = dataclasses.replace(self.pipeline_config(data_dir=data_dir, name=name, split=split,
                                                          batch_size=batch_size, augment=augment), seed=seed)
        try:
            pipeline = DataPipeline(config, process_index=process_index, process_count=process_count, train=train,
                                    statistics=(self.statistics or {}).get("groups"), metadata=metadata)
        except (ValueError, FileNotFoundError) as e:  # bad records, missing datasets, splits or commands
            raise ConfigError(f"{self.data_kind} ({name!r} in {data_dir}, split {split!r}): {e}") from e
        if self.statistics is None:
            self.statistics = pipeline.statistics_json()
            self._normalizations = {name: pipeline.normalization(0)}  # one statistics group: every source's map
        return pipeline

    def normalization(self) -> ActionNormalization:
        """The [-1, 1] map of actions (MINMAX of the training split), computed on first use or stored."""
        if self._normalizations is None:
            self.pipeline(self.config.data.train_split, 1, seed=self.config.seed)
        (normalization,) = self._normalizations.values()
        return normalization

    def _stream(self, split: str, batch_size: int, seed: int, process_index: int, process_count: int,
                train: bool):
        if batch_size % process_count:
            raise ConfigError(f"batch size {batch_size} does not divide over {process_count} hosts")
        c = self.config
        pipeline = self.pipeline(split, batch_size // process_count, seed=seed, process_index=process_index,
                                 process_count=process_count, train=train, augment=train and c.data.augment)
        state_dir = str(epath.Path(c.workdir) / "data_state") if train else None
        return pipeline_stream.PipelineStream(pipeline, state_dir, keep=c.checkpoint.keep,
                                              to_batch=lambda b: AtomicBatch.from_pipeline(b, self.model_config))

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
        self.normalization()  # computed from the training split on first use
        return {"policy": atomic_policy.KIND, "model": self.model_config.to_dict(),
                "action_normalization": maps_to_json(self._normalizations), "statistics": self.statistics,
                "commands": list(ATOMIC_COMMANDS)}

    def loss(self, params: Params, batch: AtomicBatch, rng: jax.Array) -> tuple[jax.Array, Metrics]:
        per_sample = model_lib.denoising_loss(self.model_config, params, batch.image, batch.command,
                                              batch.actions, rng, batch.image_mask)
        return per_sample.mean(), {}

    def sampler(self) -> tuple[np.ndarray, float]:
        """(timesteps, eta) of the configured sampler (config.sampling.method: "ddpm" or "ddim")."""
        s = self.config.sampling
        try:
            return diffusion.sampler_timesteps(diffusion.squared_cosine_schedule(self.model_config.diffusion_steps),
                                               s.method, s.ddim_steps, s.eta)
        except ValueError as e:
            raise ConfigError(f"config.sampling: {e}") from e

    def evaluate(self, params: Params, batch: AtomicBatch, rng: jax.Array) -> dict[str, SumCount]:
        """Sampled chunks vs the held-out targets: per-step error (waypoint units) and command following
        (the sampled chunk's band is its command), overall and per command."""
        b = batch.actions.shape[0]
        keys = jax.random.split(rng, b)
        normalized = model_lib.sample_chunks(self.model_config, params, batch.image, batch.command, keys,
                                             *self.sampler(), batch.image_mask)
        norm = self.normalization()
        sampled, target = norm.unnormalize(normalized), norm.unnormalize(batch.actions)
        step_error = jnp.linalg.norm(sampled - target, axis=-1).mean(-1)  # [B]
        follows = (chunk_band(sampled) == batch.command_index).astype(jnp.float32)
        n = jnp.asarray(b, jnp.float32)
        out = {"chunk_error": (step_error.sum(), n), "follows_command": (follows.sum(), n)}
        for i, name in enumerate(ATOMIC_COMMANDS):
            w = (batch.command_index == i).astype(jnp.float32)
            out[f"follows/{name.replace(' ', '_')}"] = ((follows * w).sum(), w.sum())
        return out

    def make_policy(self, params: Params) -> atomic_policy.AtomicPolicy:
        return atomic_policy.AtomicPolicy.from_metadata(self.metadata(), params)
