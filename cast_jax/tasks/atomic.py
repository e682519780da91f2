"""The diffusion atomic-policy task: pi_a(a_{t:t+H} | atomic command, o_t) trained on atomic segments.

Data: original (hindsight) CAST-schema RLDS episodes, read with cast_jax.data.rlds (same reader,
standardizer, navigation targets and image decoding as the VLA's pipeline), cut into atomic segments by
`cast_jax.augment.decompose`, and turned into samples by `atomic_samples`:

* every frame t of a segment is a sample of its command, with the chunk of the *source trajectory* after
  t (so a 3-step turn still gives 3 samples with full chunks, where a window that must fit inside the
  segment gives none), kept only when the chunk's own motion falls in the command's band (the chunk is
  what the policy is asked to produce for that command);
* the observation is the C frames t-C+1..t of the source trajectory (context across segment starts).

Batches draw the command uniformly among those present, then a sample of it (label balancing); the
stream position is the batch count, so resuming is exact. Actions are per-step deltas in waypoint-spacing
units (robot frame at t), mapped to [-1, 1] by the training split's per-dimension bounds.

Config fields used (configs/atomic.py): model.*, data.*, sampling.*, batch_size, eval.batch_size, seed,
cache_dir, init_from.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import shutil
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np

from cast_jax.atomic_commands import ATOMIC_COMMANDS
from cast_jax.augment.decompose import chunk_band, decompose
from cast_jax.models import atomic as model_lib
from cast_jax.models import diffusion
from cast_jax.tasks.base import Batch, Metrics, Params, SumCount
from cast_jax.train.config_loading import ConfigError

SIM_DATASET = "cast_atomic_sim"


# --- samples (pure) -------------------------------------------------------------------------------------


def atomic_samples(
    positions: np.ndarray, yaws: np.ndarray, targets: np.ndarray, *, waypoint_spacing: float, context: int
) -> tuple[np.ndarray, np.ndarray]:
    """Training samples of one trajectory: (frames [S] int, command indices [S] into ATOMIC_COMMANDS).

    Args:
      positions: [N, 2] metres; yaws: [N] radians.
      targets: [N, H, 2] the navigation targets of every frame (cast_jax.data.trajectory.navigation_targets).
      context: observation frames per sample; frames without C-1 predecessors are not samples.
    A frame is a sample of segment s when it is one of s.frames, its whole chunk lies in the recording,
    and the chunk's band (cast_jax.augment.decompose.chunk_band) is s's command.
    """
    n, horizon = targets.shape[:2]
    frames, commands = [], []
    for seg in decompose(positions, yaws, waypoint_spacing=waypoint_spacing):
        for t in seg.frames:
            if t >= context - 1 and t + horizon <= n - 1:
                frames.append(t)
                commands.append(ATOMIC_COMMANDS.index(seg.command))
    frames_arr, commands_arr = np.asarray(frames, np.int64), np.asarray(commands, np.int64)
    if not len(frames_arr):
        return frames_arr, commands_arr
    keep = np.asarray(chunk_band(targets[frames_arr])) == commands_arr
    return frames_arr[keep], commands_arr[keep]


@dataclasses.dataclass(frozen=True)
class AtomicData:
    """Samples of one split in memory. images [F, h, w, 3] uint8; windows [S, C] rows of `images` (oldest
    first); commands [S] indices into ATOMIC_COMMANDS; actions [S, H, 2] raw targets (waypoint units)."""

    images: np.ndarray
    windows: np.ndarray
    commands: np.ndarray
    actions: np.ndarray

    def counts(self) -> dict[str, int]:
        return {c: int((self.commands == i).sum()) for i, c in enumerate(ATOMIC_COMMANDS)}


def load_split(
    data_dir: str, name: str, split: str, *, input_size: tuple[int, int], context: int, horizon: int,
    process_index: int = 0, process_count: int = 1, waypoint_spacing: float | None = None,
) -> AtomicData:
    """This host's part of `split` of an RLDS dataset, decomposed into atomic samples (original episodes only)."""
    import tensorflow as tf

    from cast_jax.data import frames, rlds, trajectory
    from cast_jax.data.config import DataSource

    source = DataSource(name=name, data_dir=data_dir, split=split, branches=("hindsight",),
                        waypoint_spacing=waypoint_spacing)
    builder = rlds.open_builder(source)
    ds = rlds.read_episodes(builder, rlds.host_split(split, process_index, process_count), shuffle=False, seed=0,
                            num_threads=2)
    def prepare(episode: dict[str, Any]) -> dict[str, Any]:
        traj = rlds.standardize_cast(rlds.stack_steps(episode), source)
        targets, _ = trajectory.navigation_targets(traj["position"], traj["yaw"], traj["waypoint_spacing"], horizon)
        decode = lambda encoded: frames.decode_resize(encoded, tf.constant(True), input_size)
        return {"position": traj["position"], "yaw": traj["yaw"], "spacing": traj["waypoint_spacing"],
                "targets": targets, "frames": tf.map_fn(decode, traj["image"], fn_output_signature=tf.uint8)}

    ds = ds.filter(rlds.branch_filter(source)).map(prepare, num_parallel_calls=2, deterministic=True)
    images, windows, commands, actions = [], [], [], []
    offset = 0
    for traj in ds.as_numpy_iterator():
        t, c = atomic_samples(traj["position"], traj["yaw"], traj["targets"], waypoint_spacing=float(traj["spacing"]),
                              context=context)
        if not len(t):
            continue
        images.append(traj["frames"])
        windows.append(offset + t[:, None] - (context - 1) + np.arange(context)[None])
        commands.append(c)
        actions.append(traj["targets"][t])
        offset += len(traj["frames"])
    if not commands:
        raise ValueError(f"dataset {name!r} split {split!r} (host {process_index}/{process_count}): no atomic samples")
    return AtomicData(np.concatenate(images), np.concatenate(windows), np.concatenate(commands),
                      np.concatenate(actions).astype(np.float32))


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


# --- streams ----------------------------------------------------------------------------------------------


def action_bounds(actions: np.ndarray) -> dict[str, list[float]]:
    """Per-dimension affine map of raw chunks [S, H, D] onto [-1, 1]: raw = normalized * scale + center."""
    low, high = actions.reshape(-1, actions.shape[-1]).min(0), actions.reshape(-1, actions.shape[-1]).max(0)
    scale = np.maximum((high - low) / 2, 1e-6)
    return {"center": ((high + low) / 2).tolist(), "scale": scale.tolist()}


class AtomicStream:
    """Batches of one split: image uint8 [B, C, h, w, 3], command [B] int32 (or bytes [B, L] for a text
    command encoder), command_index int32 [B], actions float32 [B, H, 2] in [-1, 1].

    train: batch k draws commands uniformly among those present, then samples uniformly within each, from a
    generator seeded by (seed, process_index, k): the position is k alone. Otherwise: one fixed pass whose
    batches cycle through the commands (balanced), partial batch dropped.
    """

    def __init__(self, data: AtomicData, *, batch_size: int, seed: int, process_index: int, train: bool,
                 config: model_lib.AtomicModelConfig, bounds: dict[str, list[float]]):
        self.data, self.batch_size, self.seed = data, batch_size, seed
        self.process_index, self.train, self.config = process_index, train, config
        self.center, self.scale = np.asarray(bounds["center"], np.float32), np.asarray(bounds["scale"], np.float32)
        self.by_command = [np.flatnonzero(data.commands == i) for i in range(len(ATOMIC_COMMANDS))]
        self.present = [i for i, idx in enumerate(self.by_command) if len(idx)]
        self.command_inputs = model_lib.encode_commands(list(ATOMIC_COMMANDS), config)  # row i: command i
        self._batches = 0

    def get_state(self) -> dict[str, Any]:
        return {"batches": self._batches}

    def set_state(self, state: dict[str, Any]) -> None:
        self._batches = int(state["batches"])

    def _eval_order(self) -> np.ndarray:
        rng = np.random.default_rng([self.seed, 17])
        queues = [rng.permutation(self.by_command[i]) for i in self.present]
        rows = min(len(q) for q in queues)
        return np.stack([q[:rows] for q in queues], 1).reshape(-1)  # round robin, equal counts per command

    def batch(self, indices: np.ndarray) -> Batch:
        d = self.data
        actions = np.clip((d.actions[indices] - self.center) / self.scale, -1.0, 1.0)
        return {"image": d.images[d.windows[indices]], "command": self.command_inputs[d.commands[indices]],
                "command_index": d.commands[indices].astype(np.int32), "actions": actions.astype(np.float32)}

    def __iter__(self) -> Iterator[Batch]:
        if not self.train:
            order = self._eval_order()
            for k in range(self._batches, len(order) // self.batch_size):
                self._batches = k + 1
                yield self.batch(order[k * self.batch_size : (k + 1) * self.batch_size])
            return
        while True:
            rng = np.random.default_rng([self.seed, self.process_index, self._batches])
            commands = rng.choice(self.present, size=self.batch_size)
            indices = np.array([self.by_command[c][rng.integers(len(self.by_command[c]))] for c in commands])
            self._batches += 1
            yield self.batch(indices)


# --- the task -------------------------------------------------------------------------------------------


def model_config_from(config: ml_collections.ConfigDict) -> model_lib.AtomicModelConfig:
    try:
        return model_lib.AtomicModelConfig.from_dict(config.model.to_dict())
    except (TypeError, ValueError) as e:
        raise ConfigError(f"config.model: {e}") from e


class AtomicTask:
    """The atomic policy as a `Task`. Holds the loaded splits and the action bounds (real state)."""

    def __init__(self, config: ml_collections.ConfigDict, metadata: dict[str, Any] | None = None):
        self.config = config
        if metadata is None:
            self.model_config = model_config_from(config)
            self.bounds: dict[str, list[float]] | None = None
        else:
            self.model_config = model_lib.AtomicModelConfig.from_dict(metadata["model"])
            self.bounds = metadata["action_bounds"]
        self._splits: dict[tuple[str, int, int], AtomicData] = {}

    # -- data ------------------------------------------------------------------------------------------

    def data_dir(self) -> tuple[str, str]:
        """(data_dir, dataset name) of the configured source; the synthetic one is built on first use."""
        d = self.config.data
        if d.source == "rlds":
            if not d.data_dir:
                raise ConfigError("config.data.source='rlds' needs --config.data.data_dir (a TFDS folder)")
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

    def split(self, split: str, process_index: int, process_count: int) -> AtomicData:
        key = (split, process_index, process_count)
        if key not in self._splits:
            data_dir, name = self.data_dir()
            cfg = self.model_config
            self._splits[key] = load_split(data_dir, name, split, input_size=cfg.input_size, context=cfg.context,
                                           horizon=cfg.horizon, process_index=process_index,
                                           process_count=process_count,
                                           waypoint_spacing=self.config.data.waypoint_spacing or None)
        return self._splits[key]

    def action_bounds(self) -> dict[str, list[float]]:
        """The [-1, 1] map of actions, from the whole training split (identical on every host), or stored."""
        if self.bounds is None:
            self.bounds = action_bounds(self.split(self.config.data.train_split, 0, 1).actions)
        return self.bounds

    def _stream(self, split: str, batch_size: int, seed: int, process_index: int, process_count: int,
                train: bool) -> AtomicStream:
        if batch_size % process_count:
            raise ConfigError(f"batch size {batch_size} does not divide over {process_count} hosts")
        return AtomicStream(self.split(split, process_index, process_count), batch_size=batch_size // process_count,
                            seed=seed, process_index=process_index, train=train, config=self.model_config,
                            bounds=self.action_bounds())

    # -- Task protocol -----------------------------------------------------------------------------------

    def train_stream(self, process_index: int, process_count: int) -> AtomicStream:
        return self._stream(self.config.data.train_split, self.config.batch_size, self.config.seed, process_index,
                            process_count, train=True)

    def eval_stream(self, process_index: int, process_count: int) -> AtomicStream | None:
        if not self.config.data.eval_split:
            return None
        return self._stream(self.config.data.eval_split, self.config.eval.batch_size, self.config.seed + 1,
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
        return {"model": self.model_config.to_dict(), "action_bounds": self.action_bounds(),
                "commands": list(ATOMIC_COMMANDS)}

    def loss(self, params: Params, batch: Batch, rng: jax.Array) -> tuple[jax.Array, Metrics]:
        per_sample = model_lib.denoising_loss(self.model_config, params, batch["image"], batch["command"],
                                              batch["actions"], rng)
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
                                             *self.sampler())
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
