"""Opening RLDS datasets and standardizing their episodes into one trajectory layout.

A *trajectory* (the output of a standardizer; T steps, K instructions) is a dict of tensors::

    image           [T] string   encoded frame; b"" where not observed
    observed        [T] bool     the frame is a real observation
    instructions    [K] string   candidate instructions (empty strings are ignored)
    episode_id      []  string   for error messages and metrics
    branch_id       []  int32    cast_jax.data.schema.Branch
    branch_index    []  int32    counterfactual branch frame b, else -1
  navigation standardizers add:
    position        [T, 2] f32   world frame, metres
    yaw             [T] f32      radians
    waypoint_spacing [] f32      metres per step
  per-step standardizers (manipulation: Bridge, the CAST schema with actions) add:
    action          [T, D] f32   the action taken at each step

New data needs only a `Standardizer`: a function from the raw episode (steps already stacked into
[T, ...] tensors) to this layout, plus the kind of targets it produces.
"""

from __future__ import annotations

import dataclasses
import re
import sys
from collections.abc import Callable, Mapping
from typing import Any, Literal

import numpy as np
import tensorflow as tf
import tensorflow_datasets as tfds

from cast_jax.data.config import DataSource
from cast_jax.data.schema import BRANCH_NAMES, Branch
from cast_jax.errors import ConfigError, InputError

Trajectory = dict[str, tf.Tensor]
StandardizeFn = Callable[[Mapping[str, Any], DataSource], Trajectory]


class DatasetNotFoundError(FileNotFoundError, InputError):
    """No RLDS dataset of that name (and config/version) under the data directory."""


class BadEpisodeError(InputError, ValueError):
    """An episode with invalid content (raised from the pipeline with dataset, episode and field)."""


class CorruptRecordError(OSError, InputError):
    """A TFRecord file that cannot be read (names the dataset, file and record index)."""


BAD_EPISODE_TAG = "cast_jax bad episode:"


@dataclasses.dataclass(frozen=True)
class Standardizer:
    """How to read one RLDS layout.

    Attributes:
      name: short name (part of the statistics key).
      fn: (raw episode with stacked steps, source) -> trajectory (module docstring).
      kind: "navigation" (targets from poses) or "per_step" (targets = the next H actions).
      action_dim: D of the targets.
      unnormalized_dims: target dimensions that must never be normalized (e.g. an absolute gripper).
      branched: the layout is the CAST schema's (`episode_metadata/branch`), so sources can select branches;
        other layouts hold original episodes only, read as hindsight.
    """

    name: str
    fn: StandardizeFn
    kind: Literal["navigation", "per_step"]
    action_dim: int
    unnormalized_dims: tuple[int, ...] = ()
    branched: bool = False


# ---------------------------------------------------------------------------------------------------
# Opening


_NAME = re.compile(r"^(?P<name>[\w-]+)(?:/(?P<config>[\w.-]+))?(?::(?P<version>[\d.]+))?$")


def _versions(path: str) -> list[str]:
    if not tf.io.gfile.isdir(path):
        return []
    names = [n.rstrip("/") for n in tf.io.gfile.listdir(path)]
    return sorted(
        (n for n in names if re.fullmatch(r"\d+\.\d+\.\d+", n) and tf.io.gfile.exists(f"{path}/{n}/dataset_info.json")),
        key=lambda v: tuple(int(x) for x in v.split(".")),
    )


def list_datasets(data_dir: str) -> list[str]:
    """Every "name" or "name/config" with a built version under `data_dir`."""
    out = []
    if not tf.io.gfile.isdir(data_dir):
        return out
    for name in sorted(n.rstrip("/") for n in tf.io.gfile.listdir(data_dir)):
        base = f"{data_dir}/{name}"
        if _versions(base):
            out.append(name)
        elif tf.io.gfile.isdir(base):
            out += [f"{name}/{c.rstrip('/')}" for c in sorted(tf.io.gfile.listdir(base)) if _versions(f"{base}/{c}")]
    return out


def dataset_directory(name: str, data_dir: str) -> str:
    """Resolves "name[/config][:version]" under `data_dir` to the built version's directory.

    Without a version the newest is used; without a config the only one (or an error listing them).
    """
    data_dir = str(data_dir).rstrip("/")
    m = _NAME.match(name)
    if not m:
        raise DatasetNotFoundError(f"dataset name {name!r} is not of the form name[/config][:version]")
    base = f"{data_dir}/{m['name']}"
    if m["config"]:
        base = f"{base}/{m['config']}"
    elif not _versions(base) and tf.io.gfile.isdir(base):
        configs = [c.rstrip("/") for c in tf.io.gfile.listdir(base) if _versions(f"{base}/{c.rstrip('/')}")]
        if len(configs) == 1:
            base = f"{base}/{configs[0]}"
        elif configs:
            raise DatasetNotFoundError(f"dataset {name!r} in {data_dir} has configs {sorted(configs)}: name one")
    versions = _versions(base)
    if not versions:
        raise DatasetNotFoundError(
            f"unknown dataset {name!r}: nothing built under {base}. Datasets in {data_dir}: "
            f"{list_datasets(data_dir) or 'none'}"
        )
    if m["version"] and m["version"] not in versions:
        raise DatasetNotFoundError(f"dataset {name!r}: version {m['version']} not built (have {versions})")
    return f"{base}/{m['version'] or versions[-1]}"


def open_builder(source: DataSource) -> tfds.core.DatasetBuilder:
    return tfds.builder_from_directory(dataset_directory(source.name, source.data_dir))


def _skip_image_decoding(features: tfds.features.FeatureConnector) -> Any:
    """Decoders that keep every Image feature encoded (decoding happens after the shuffle)."""
    if isinstance(features, tfds.features.Image):
        return tfds.decode.SkipDecoding()
    if isinstance(features, tfds.features.Dataset | tfds.features.Sequence):
        return _skip_image_decoding(features.feature)
    if isinstance(features, tfds.features.FeaturesDict):
        out = {k: _skip_image_decoding(v) for k, v in features.items()}
        out = {k: v for k, v in out.items() if v is not None}
        return out or None
    return None


def host_split(split: str, process_index: int, process_count: int) -> Any:
    """This host's part of `split`: disjoint contiguous record ranges whose union is the split."""
    if not 0 <= process_index < process_count:
        raise ValueError(f"need 0 <= process_index < process_count, got {process_index}, {process_count}")
    if process_count == 1:
        return split
    return tfds.even_splits(split, n=process_count, drop_remainder=False)[process_index]


def read_episodes(
    builder: tfds.core.DatasetBuilder,
    split: Any,
    *,
    shuffle: bool,
    seed: int,
    num_threads: int,
) -> tf.data.Dataset:
    """Raw RLDS episodes (images still encoded) with `tfds_id` added; `steps` is a nested dataset."""
    read_config = tfds.ReadConfig(
        shuffle_seed=seed,
        add_tfds_id=True,
        interleave_cycle_length=4 if shuffle else 1,
        num_parallel_calls_for_interleave_files=min(4, num_threads) if shuffle else 1,
        num_parallel_calls_for_decode=num_threads,
        try_autocache=False,  # never cache whole datasets in RAM behind the user's back
    )
    return builder.as_dataset(
        split=split, shuffle_files=shuffle, read_config=read_config,
        decoders=_skip_image_decoding(builder.info.features),
    )


def stack_steps(episode: Mapping[str, Any]) -> dict[str, Any]:
    """Replaces the nested `steps` dataset by its steps stacked into [T, ...] tensors."""
    steps = episode["steps"].batch(2**31 - 1).get_single_element()
    return {**episode, "steps": steps}


# ---------------------------------------------------------------------------------------------------
# Standardizers


def _branch_id(name: tf.Tensor) -> tf.Tensor:
    table = tf.constant(list(BRANCH_NAMES))
    hits = tf.where(tf.equal(table, name))[:, 0]
    return tf.cast(tf.cond(tf.size(hits) > 0, lambda: hits[0], lambda: tf.constant(-1, tf.int64)), tf.int32)


def _cast_common(episode: Mapping[str, Any]) -> Trajectory:
    steps, meta = episode["steps"], episode["episode_metadata"]
    return {
        "image": steps["observation"]["image"],
        "observed": steps["is_observed"],
        "instructions": meta["instructions"],
        "episode_id": meta["episode_id"],
        "branch_id": _branch_id(meta["branch"]),
        "branch_index": meta["branch_index"],
    }


def standardize_cast(episode: Mapping[str, Any], source: DataSource) -> Trajectory:
    """The CAST schema (cast_jax.data.schema): GNM builds, the synthetic world, augmentation outputs."""
    steps, meta = episode["steps"], episode["episode_metadata"]
    spacing = meta["waypoint_spacing"] if source.waypoint_spacing is None else tf.constant(source.waypoint_spacing)
    return {
        **_cast_common(episode),
        "position": tf.cast(steps["observation"]["position"], tf.float32),
        "yaw": tf.cast(tf.reshape(steps["observation"]["yaw"], [-1]), tf.float32),
        "waypoint_spacing": tf.cast(spacing, tf.float32),
    }


def standardize_cast_actions(episode: Mapping[str, Any], source: DataSource) -> Trajectory:
    """The CAST schema with per-step actions (manipulation branches): targets are the stored actions."""
    return {**_cast_common(episode), "action": tf.cast(episode["steps"]["action"], tf.float32)}


def _episode_id(episode: Mapping[str, Any]) -> tf.Tensor:
    meta = episode.get("episode_metadata", {})
    if "file_path" in meta:
        return tf.strings.join([meta["file_path"], episode["tfds_id"]], separator=" @ ")
    return episode["tfds_id"]


def _per_step_common(episode: Mapping[str, Any], image: tf.Tensor) -> Trajectory:
    steps = episode["steps"]
    t = tf.shape(image)[0]
    # One instruction per episode in these datasets, repeated on every step: keep the first.
    instructions = steps["language_instruction"][:1] if "language_instruction" in steps else tf.zeros([0], tf.string)
    return {
        "image": image,
        "observed": tf.ones([t], tf.bool),
        "instructions": instructions,
        "episode_id": _episode_id(episode),
        "branch_id": tf.constant(int(Branch.HINDSIGHT), tf.int32),
        "branch_index": tf.constant(-1, tf.int32),
    }


def bridge_features(image_size: tuple[int, int], *, cameras: tuple[str, ...] = ("image_0",), action_dim: int = 7,
                    state_dim: int = 7) -> tfds.features.FeaturesDict:
    """The step/episode layout of Bridge as published in Open X-Embodiment (`bridge_dataset`): JPEG frames of
    `cameras` (H, W, 3) uint8, state [state_dim], action [action_dim], the instruction, reward, discount, RLDS
    flags, and episode_metadata file_path / episode_id (what `standardize_bridge` reads)."""
    image = tfds.features.Image(shape=(*image_size, 3), dtype=np.uint8, encoding_format="jpeg")
    step = tfds.features.FeaturesDict({
        "observation": tfds.features.FeaturesDict({
            **{camera: image for camera in cameras},
            "state": tfds.features.Tensor(shape=(state_dim,), dtype=np.float32),
        }),
        "action": tfds.features.Tensor(shape=(action_dim,), dtype=np.float32),
        "language_instruction": tfds.features.Text(),
        "reward": tfds.features.Scalar(dtype=np.float32),
        "discount": tfds.features.Scalar(dtype=np.float32),
        "is_first": np.bool_,
        "is_last": np.bool_,
        "is_terminal": np.bool_,
    })
    metadata = tfds.features.FeaturesDict({"file_path": tfds.features.Text(),
                                           "episode_id": tfds.features.Scalar(dtype=np.int32)})
    return tfds.features.FeaturesDict({"steps": tfds.features.Dataset(step), "episode_metadata": metadata})


def standardize_bridge(episode: Mapping[str, Any], source: DataSource) -> Trajectory:
    """Bridge as published in Open X-Embodiment: image_0, 7-D actions (6 EE deltas + gripper), instruction."""
    obs = episode["steps"]["observation"]
    image = obs["image_0"] if "image_0" in obs else obs["image"]
    return {**_per_step_common(episode, image), "action": tf.cast(episode["steps"]["action"], tf.float32)}


def standardize_navbench(episode: Mapping[str, Any], source: DataSource) -> Trajectory:
    """The benchmark dataset: one image, 2-D per-step actions, one instruction."""
    image = episode["steps"]["observation"]["image"]
    return {**_per_step_common(episode, image), "action": tf.cast(episode["steps"]["action"], tf.float32)}


# The built-in layouts by the name a DataSource (or config.data.standardize) gives.
STANDARDIZERS: Mapping[str, Standardizer] = {
    "cast": Standardizer("cast", standardize_cast, "navigation", 2, branched=True),
    "cast_manip": Standardizer("cast_manip", standardize_cast_actions, "per_step", 7, unnormalized_dims=(6,),
                               branched=True),
    "bridge": Standardizer("bridge", standardize_bridge, "per_step", 7, unnormalized_dims=(6,)),
    "navbench": Standardizer("navbench", standardize_navbench, "per_step", 2),
}


def get_standardizer(spec: str | Standardizer, key: str = "DataSource.standardize") -> Standardizer:
    """The Standardizer `spec` names; an unknown name is a ConfigError naming `key` (where it was set)."""
    if isinstance(spec, Standardizer):
        return spec
    if spec not in STANDARDIZERS:
        raise ConfigError(f"{key}={spec!r}: unknown standardizer; expected one of {sorted(STANDARDIZERS)} "
                          "(or pass a cast_jax.data.rlds.Standardizer)")
    return STANDARDIZERS[spec]


def branch_filter(source: DataSource) -> Callable[[Mapping[str, Any]], tf.Tensor] | None:
    """Predicate on raw episodes keeping `source.branches` (CAST schema), or None to keep all."""
    if not source.branches:
        return None
    for b in source.branches:
        Branch.parse(b)  # fail early on typos
    wanted = tf.constant([Branch.parse(b).label for b in source.branches])
    return lambda episode: tf.reduce_any(tf.equal(wanted, episode["episode_metadata"]["branch"]))


# ---------------------------------------------------------------------------------------------------
# Validation


@dataclasses.dataclass(frozen=True)
class Check:
    field: str
    problem: str


CHECKS: tuple[Check, ...] = (
    Check("position/yaw", "NaN or inf"),
    Check("action", "NaN or inf"),
    Check("image", "an observed step has no image"),
    Check("steps", "episode shorter than the action horizon"),
)


def episode_problems(traj: Trajectory, kind: str, horizon: int, allow_short: bool) -> tf.Tensor:
    """[len(CHECKS)] bool: which checks the trajectory fails."""
    if kind == "navigation":
        pose_bad = ~(tf.reduce_all(tf.math.is_finite(traj["position"])) & tf.reduce_all(tf.math.is_finite(traj["yaw"])))
        action_bad = tf.constant(False)
        # H targets at t need poses t..t+H
        needed = horizon + 1
    else:
        pose_bad = tf.constant(False)
        action_bad = ~tf.reduce_all(tf.math.is_finite(traj["action"]))
        needed = horizon
    missing_image = tf.reduce_any(traj["observed"] & tf.equal(tf.strings.length(traj["image"]), 0))
    short = tf.constant(False) if allow_short else tf.shape(traj["observed"])[0] < needed
    return tf.stack([pose_bad, action_bad, missing_image, short])


def problem_message(label: str, episode_id: tf.Tensor, problems: tf.Tensor) -> tf.Tensor:
    """A string naming the dataset, the episode and the first failing field."""
    texts = tf.constant([f"field {c.field}: {c.problem}" for c in CHECKS])
    first = tf.argmax(tf.cast(problems, tf.int32))
    return tf.strings.join([f"{BAD_EPISODE_TAG} dataset {label!r}, episode '", episode_id, "', ", texts[first]])


class SkipCounter:
    """Counts skipped episodes per (source, check); lives in tf.Variables so tf.data functions can count."""

    def __init__(self, labels: list[str]):
        self.labels = list(labels)
        self._counts = tf.Variable(tf.zeros([len(labels), len(CHECKS) + 1], tf.int64), trainable=False)

    NO_INSTRUCTION = len(CHECKS)

    def add(self, source_index: int, problems: tf.Tensor) -> tf.Operation:
        row = tf.concat([tf.cast(problems, tf.int64), [0]], 0)
        first = tf.one_hot(tf.argmax(row), len(CHECKS) + 1, dtype=tf.int64) * tf.cast(tf.reduce_any(problems), tf.int64)
        return self._counts.scatter_nd_add([[source_index]], first[None])

    def add_no_instruction(self, source_index: int) -> tf.Operation:
        return self._counts.scatter_nd_add([[source_index, self.NO_INSTRUCTION]], tf.constant([1], tf.int64))

    def as_dict(self) -> dict[str, dict[str, int]]:
        names = [c.field for c in CHECKS] + ["instructions"]
        counts = self._counts.numpy()
        return {
            label: {n: int(c) for n, c in zip(names, row, strict=True) if c}
            for label, row in zip(self.labels, counts, strict=True)
        }


def validated(
    ds: tf.data.Dataset,
    *,
    label: str,
    source_index: int,
    kind: str,
    horizon: int,
    allow_short: bool,
    on_bad: str,
    counter: SkipCounter,
) -> tf.data.Dataset:
    """Raises on bad trajectories (error mode) or drops and counts them with a warning (skip mode)."""

    def check(traj: Trajectory) -> Trajectory:
        problems = episode_problems(traj, kind, horizon, allow_short)
        message = problem_message(label, traj["episode_id"], problems)
        assertion = tf.debugging.Assert(~tf.reduce_any(problems), [message])
        with tf.control_dependencies([assertion]):
            return {k: tf.identity(v) for k, v in traj.items()}

    def keep(traj: Trajectory) -> tf.Tensor:
        problems = episode_problems(traj, kind, horizon, allow_short)

        def skip():
            with tf.control_dependencies([counter.add(source_index, problems)]):
                message = problem_message(label, traj["episode_id"], problems)
                log = tf.print("skipping:", message, output_stream=sys.stderr)
            with tf.control_dependencies([log]):
                return tf.constant(False)

        return tf.cond(tf.reduce_any(problems), skip, lambda: tf.constant(True))

    if on_bad == "error":
        return ds.map(check, num_parallel_calls=tf.data.AUTOTUNE, deterministic=True)
    return ds.filter(keep)
