"""The CAST branch schema: one RLDS episode layout for original, counterfactual and atomic data.

Every stage that writes episodes (the GNM builder, the synthetic world, the augmentation pipeline) goes
through `Episode` and `write_episodes`, so the readers in this package see one layout::

    steps[i]:
      observation/image     bytes    encoded JPEG/PNG of frame i; b"" where is_observed[i] is False
      observation/position  [2] f32  world-frame position (metres; manipulation: the end effector's x, y)
      observation/yaw       f32      world-frame heading (radians; manipulation: the end effector's yaw)
      action                [D] f32  only in datasets written with `action_dim` (manipulation): the action
                                     taken at step i (Bridge: 7-D deltas + gripper)
      is_observed           bool     True where frame i has a real camera observation
      is_first, is_last, is_terminal bool  (RLDS conventions)
    episode_metadata:
      episode_id            str      unique within the dataset
      dataset_name          str      e.g. "recon", "sim_office" (selects the waypoint spacing)
      file_path             str      where the source trajectory came from
      waypoint_spacing      f32      metres per step
      branch                str      "hindsight" | "counterfactual" | "atomic"
      instructions          [K] str  language labels of the whole episode (K may be 0)
      source_episode_id     str      episode this one was cut from ("" for originals)
      source_start          i32      index in the source episode of this episode's step 0
      branch_index          i32      local index of the branch frame b (counterfactual), else -1
      atomic_command        str      the counterfactual's / segment's atomic command, else "" (navigation:
                                     one of ATOMIC_COMMANDS; manipulation: a subtask or move label)
      counterfactual_index  i32      which counterfactual of that branch frame, else -1

Branches:
  * hindsight: original frames (observed) + a list of instructions (possibly empty), optionally followed
    by up to H unobserved future poses of the source (no images): a window cut from a longer trajectory
    keeps where the robot went next, so its last frames' chunks are real motion, not padding.
  * counterfactual: the original prefix up to and including the branch frame b, followed by the H
    atomic-policy poses after b. The counterfactual is given as H+1 poses, the first being the pose at
    b; steps after b have is_observed False and no image. One instruction.
  * atomic: a segment of an original episode (observed, with the same optional future tail); its only
    instruction is the atomic label.
  * a manipulation counterfactual (per-step actions, non-chunked): the original prefix up to and including
    the branch frame b, whose last action, at b, is the atomic policy's; every step observed, one
    instruction. Its actions before b are the recorded ones.

There are no placeholder images and no zero-delta tricks: a reader decides which frames train from
`is_observed` and `branch_index` alone (see `cast_jax.data.trajectory.train_frame_mask`).
"""

from __future__ import annotations

import dataclasses
import enum
import io
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from cast_jax.atomic_commands import ATOMIC_COMMANDS

# 1.1.0: optional per-step `action` (manipulation); a dataset without it is a 1.0.0 one and reads as before.
SCHEMA_VERSION = "1.1.0"


class Branch(enum.IntEnum):
    """Which kind of data an episode is; the integer is the batch's `branch_id`."""

    HINDSIGHT = 0
    COUNTERFACTUAL = 1
    ATOMIC = 2

    @property
    def label(self) -> str:
        return self.name.lower()

    @classmethod
    def parse(cls, value: str | int | Branch) -> Branch:
        if isinstance(value, str):
            try:
                return cls[value.upper()]
            except KeyError:
                raise ValueError(f"unknown branch {value!r}; expected one of {[b.label for b in cls]}") from None
        return cls(value)


BRANCH_NAMES: tuple[str, ...] = tuple(b.label for b in Branch)


def episode_features(action_dim: int | None = None):
    """The tfds FeaturesDict of the schema above (imported lazily: writers of numpy data need no TF); with
    `action_dim`, steps carry their [action_dim] action."""
    import tensorflow_datasets as tfds

    actions = {} if action_dim is None else {"action": tfds.features.Tensor(shape=(action_dim,), dtype=np.float32)}
    step = tfds.features.FeaturesDict(
        {
            "observation": tfds.features.FeaturesDict(
                {
                    # Encoded bytes rather than tfds Image: unobserved steps hold b"", never a fake image,
                    # and readers shuffle the bytes before decoding.
                    "image": tfds.features.Tensor(shape=(), dtype=np.object_),
                    "position": tfds.features.Tensor(shape=(2,), dtype=np.float32),
                    "yaw": tfds.features.Tensor(shape=(), dtype=np.float32),
                }
            ),
            **actions,
            "is_observed": tfds.features.Tensor(shape=(), dtype=np.bool_),
            "is_first": tfds.features.Tensor(shape=(), dtype=np.bool_),
            "is_last": tfds.features.Tensor(shape=(), dtype=np.bool_),
            "is_terminal": tfds.features.Tensor(shape=(), dtype=np.bool_),
        }
    )
    metadata = tfds.features.FeaturesDict(
        {
            "episode_id": tfds.features.Text(),
            "dataset_name": tfds.features.Text(),
            "file_path": tfds.features.Text(),
            "waypoint_spacing": tfds.features.Tensor(shape=(), dtype=np.float32),
            "branch": tfds.features.Text(),
            "instructions": tfds.features.Sequence(tfds.features.Text()),
            "source_episode_id": tfds.features.Text(),
            "source_start": tfds.features.Tensor(shape=(), dtype=np.int32),
            "branch_index": tfds.features.Tensor(shape=(), dtype=np.int32),
            "atomic_command": tfds.features.Text(),
            "counterfactual_index": tfds.features.Tensor(shape=(), dtype=np.int32),
        }
    )
    return tfds.features.FeaturesDict({"steps": tfds.features.Dataset(step), "episode_metadata": metadata})


def encode_image(image: np.ndarray, fmt: str = "jpeg", quality: int = 95) -> bytes:
    """[H, W, 3] uint8 -> encoded bytes."""
    from PIL import Image

    if image.dtype != np.uint8 or image.ndim != 3 or image.shape[-1] != 3:
        raise ValueError(f"expected a uint8 [H, W, 3] image, got {image.dtype} {image.shape}")
    buf = io.BytesIO()
    if fmt == "jpeg":
        Image.fromarray(image).save(buf, format="JPEG", quality=quality)
    elif fmt == "png":
        Image.fromarray(image).save(buf, format="PNG")
    else:
        raise ValueError(f"unsupported image format {fmt!r} (jpeg or png)")
    return buf.getvalue()


@dataclasses.dataclass(frozen=True, eq=False)
class Episode:
    """One episode of the CAST schema, validated on construction.

    Attributes (N = number of steps):
      images: N encoded images; b"" exactly where `observed` is False.
      positions: [N, 2] world-frame positions (metres).
      yaws: [N] world-frame headings (radians).
      observed: [N] bool.
      actions: [N, D] float32 per-step actions (manipulation), or None (navigation: targets come from poses).
      Other fields: see the module docstring.
    """

    episode_id: str
    dataset_name: str
    branch: Branch
    images: Sequence[bytes]
    positions: np.ndarray
    yaws: np.ndarray
    observed: np.ndarray
    instructions: tuple[str, ...]
    waypoint_spacing: float
    file_path: str = ""
    source_episode_id: str = ""
    source_start: int = 0
    branch_index: int = -1
    atomic_command: str = ""
    counterfactual_index: int = -1
    actions: np.ndarray | None = None

    def __post_init__(self):
        where = f"dataset {self.dataset_name!r}, episode {self.episode_id!r}"
        n = len(self.images)
        positions = np.asarray(self.positions, np.float64)
        yaws = np.asarray(self.yaws, np.float64).reshape(-1)
        observed = np.asarray(self.observed, bool).reshape(-1)
        object.__setattr__(self, "positions", positions)
        object.__setattr__(self, "yaws", yaws)
        object.__setattr__(self, "observed", observed)
        object.__setattr__(self, "instructions", tuple(self.instructions))
        object.__setattr__(self, "branch", Branch.parse(self.branch))
        if n == 0:
            raise ValueError(f"{where}: an episode needs at least one step")
        if positions.shape != (n, 2):
            raise ValueError(f"{where}, field position: shape {positions.shape}, expected ({n}, 2) for {n} images")
        if yaws.shape != (n,):
            raise ValueError(f"{where}, field yaw: {yaws.shape[0]} values for {n} images")
        if observed.shape != (n,):
            raise ValueError(f"{where}, field is_observed: {observed.shape[0]} values for {n} images")
        for field, values in (("position", positions), ("yaw", yaws)):
            bad = np.flatnonzero(~np.isfinite(values.reshape(n, -1)).all(-1))
            if bad.size:
                raise ValueError(f"{where}, field {field}: NaN or inf at steps {bad[:10].tolist()}")
        for i, (img, obs) in enumerate(zip(self.images, observed, strict=True)):
            if bool(obs) != (len(img) > 0):
                state = "observed but has no image" if obs else "not observed but has an image"
                raise ValueError(f"{where}, field image: step {i} is {state}")
        if not self.waypoint_spacing > 0:
            raise ValueError(f"{where}, field waypoint_spacing: must be > 0, got {self.waypoint_spacing}")
        if self.actions is not None:
            actions = np.asarray(self.actions, np.float32)
            object.__setattr__(self, "actions", actions)
            if actions.ndim != 2 or actions.shape[0] != n or actions.shape[1] < 1:
                raise ValueError(f"{where}, field action: shape {actions.shape}, expected ({n}, D) for {n} images")
            bad = np.flatnonzero(~np.isfinite(actions).all(-1))
            if bad.size:
                raise ValueError(f"{where}, field action: NaN or inf at steps {bad[:10].tolist()}")
        # Navigation's atomic commands are a fixed set; manipulation's are subtask and move labels.
        elif self.atomic_command and self.atomic_command not in ATOMIC_COMMANDS:
            raise ValueError(f"{where}, field atomic_command: {self.atomic_command!r} is not one of {ATOMIC_COMMANDS}")
        if self.branch is Branch.COUNTERFACTUAL:
            b = self.branch_index
            if not 0 <= b < n or not observed[: b + 1].all() or observed[b + 1 :].any():
                raise ValueError(f"{where}, field is_observed: a counterfactual must be observed exactly on [0, {b}]")
            if len(self.instructions) != 1 or not self.atomic_command or self.counterfactual_index < 0:
                raise ValueError(
                    f"{where}: a counterfactual needs one instruction, an atomic command and a counterfactual index"
                )
        else:
            k = int(np.argmin(observed)) if not observed.all() else n
            if k == 0 or observed[k:].any():
                raise ValueError(f"{where}, field is_observed: {self.branch.label} episodes are observed on a prefix "
                                 "(at least one frame), then only future poses may follow")
            if self.branch_index != -1:
                raise ValueError(f"{where}, field branch_index: only counterfactual episodes have a branch frame")
        if self.branch is Branch.ATOMIC and (not self.atomic_command or self.instructions != (self.atomic_command,)):
            raise ValueError(f"{where}: an atomic episode's only instruction is its atomic command")

    def __len__(self) -> int:
        return len(self.images)

    def to_example(self) -> dict[str, Any]:
        """The nested dict that `episode_features().encode_example` takes."""
        n = len(self)
        steps = [
            {
                "observation": {
                    "image": self.images[i],
                    "position": self.positions[i].astype(np.float32),
                    "yaw": np.float32(self.yaws[i]),
                },
                **({} if self.actions is None else {"action": self.actions[i]}),
                "is_observed": bool(self.observed[i]),
                "is_first": i == 0,
                "is_last": i == n - 1,
                # A cut or synthetic ending is not a task's terminal state.
                "is_terminal": False,
            }
            for i in range(n)
        ]
        metadata = {
            "episode_id": self.episode_id,
            "dataset_name": self.dataset_name,
            "file_path": self.file_path,
            "waypoint_spacing": np.float32(self.waypoint_spacing),
            "branch": self.branch.label,
            "instructions": list(self.instructions),
            "source_episode_id": self.source_episode_id,
            "source_start": np.int32(self.source_start),
            "branch_index": np.int32(self.branch_index),
            "atomic_command": self.atomic_command,
            "counterfactual_index": np.int32(self.counterfactual_index),
        }
        return {"steps": steps, "episode_metadata": metadata}


def hindsight_episode(
    episode_id: str,
    dataset_name: str,
    images: Sequence[bytes],
    positions: np.ndarray,
    yaws: np.ndarray,
    instructions: Iterable[str],
    waypoint_spacing: float,
    *,
    file_path: str = "",
    source_episode_id: str = "",
    source_start: int = 0,
    future_positions: np.ndarray | None = None,
    future_yaws: np.ndarray | None = None,
    actions: np.ndarray | None = None,
) -> Episode:
    """Original frames (all observed) with a (possibly empty) list of instructions; `future_positions` [F, 2]
    and `future_yaws` [F] are the source's poses after the last frame, kept as unobserved steps; `actions`
    [N + F, D] the per-step actions of a manipulation episode."""
    future_positions = np.zeros((0, 2)) if future_positions is None else np.asarray(future_positions, np.float64)
    future_yaws = np.zeros(0) if future_yaws is None else np.asarray(future_yaws, np.float64).reshape(-1)
    n, f = len(images), len(future_positions)
    return Episode(
        episode_id=episode_id,
        dataset_name=dataset_name,
        branch=Branch.HINDSIGHT,
        images=[*images, *([b""] * f)],
        positions=np.concatenate([np.asarray(positions, np.float64).reshape(-1, 2), future_positions]),
        yaws=np.concatenate([np.asarray(yaws, np.float64).reshape(-1), future_yaws]),
        observed=np.arange(n + f) < n,
        instructions=tuple(instructions),
        waypoint_spacing=waypoint_spacing,
        file_path=file_path,
        source_episode_id=source_episode_id,
        source_start=source_start,
        actions=actions,
    )


def headings(positions: np.ndarray, start_yaw: float, min_step: float) -> np.ndarray:
    """[M, 2] -> [M] direction of travel into each point; kept from the previous point when not moving."""
    out = np.empty(len(positions))
    out[0] = start_yaw
    for i in range(1, len(positions)):
        d = positions[i] - positions[i - 1]
        out[i] = np.arctan2(d[1], d[0]) if np.hypot(*d) > min_step else out[i - 1]
    return out


def counterfactual_episode(
    source: Episode,
    *,
    start: int,
    branch_frame: int,
    counterfactual_positions: np.ndarray,
    instruction: str,
    atomic_command: str,
    counterfactual_index: int,
    counterfactual_yaws: np.ndarray | None = None,
    episode_id: str | None = None,
    tolerance: float = 1e-4,
) -> Episode:
    """The prefix `source[start : branch_frame + 1]` followed by a counterfactual ending.

    Args:
      source: a fully observed episode (hindsight branch).
      start, branch_frame: indices into `source`; the prefix is start..branch_frame inclusive.
      counterfactual_positions: [H+1, 2] world-frame poses; row 0 must be the pose at `branch_frame`.
      counterfactual_yaws: [H+1] headings; by default the direction of travel (only the heading at the
        branch frame matters for training targets, and that one comes from the source).
    """
    where = f"dataset {source.dataset_name!r}, episode {source.episode_id!r}"
    if source.actions is not None:
        raise ValueError(f"{where}: an episode with per-step actions branches with manipulation_counterfactual")
    if not source.observed.all():
        raise ValueError(f"{where}: counterfactuals branch off fully observed episodes")
    if not 0 <= start <= branch_frame < len(source):
        raise ValueError(f"{where}: need 0 <= start <= branch_frame < {len(source)}, got {start}, {branch_frame}")
    cf = np.asarray(counterfactual_positions, np.float64)
    if cf.ndim != 2 or cf.shape[0] < 2 or cf.shape[1] != 2:
        raise ValueError(f"{where}, field counterfactual_positions: expected [H+1, 2] with H >= 1, got {cf.shape}")
    if not np.isfinite(cf).all():
        raise ValueError(f"{where}, field counterfactual_positions: NaN or inf")
    gap = float(np.abs(cf[0] - source.positions[branch_frame]).max())
    if gap > tolerance:
        raise ValueError(
            f"{where}, field counterfactual_positions: row 0 must be the pose at branch frame {branch_frame} "
            f"(off by {gap:.3g} m)"
        )
    if counterfactual_yaws is None:
        cf_yaws = headings(cf, source.yaws[branch_frame], 1e-3 * source.waypoint_spacing)
    else:
        cf_yaws = np.asarray(counterfactual_yaws, np.float64).reshape(-1)
    b = branch_frame - start
    n_future = cf.shape[0] - 1
    return Episode(
        episode_id=episode_id or f"{source.episode_id}/cf{start}-{branch_frame}-{counterfactual_index}",
        dataset_name=source.dataset_name,
        branch=Branch.COUNTERFACTUAL,
        images=[*source.images[start : branch_frame + 1], *([b""] * n_future)],
        positions=np.concatenate([source.positions[start : branch_frame + 1], cf[1:]]),
        yaws=np.concatenate([source.yaws[start : branch_frame + 1], cf_yaws[1:]]),
        observed=np.arange(b + 1 + n_future) <= b,
        instructions=(instruction,),
        waypoint_spacing=source.waypoint_spacing,
        file_path=source.file_path,
        source_episode_id=source.episode_id,
        source_start=source.source_start + start,
        branch_index=b,
        atomic_command=atomic_command,
        counterfactual_index=counterfactual_index,
    )


def manipulation_counterfactual(
    source: Episode,
    *,
    start: int,
    branch_frame: int,
    action: np.ndarray,
    instruction: str,
    atomic_command: str,
    counterfactual_index: int,
    episode_id: str | None = None,
) -> Episode:
    """The prefix `source[start : branch_frame + 1]` whose action at the branch frame is `action` [D], the
    atomic policy's (non-chunked) action for `atomic_command`, labeled with the counterfactual `instruction`.

    `source` is a fully observed episode with per-step actions; the prefix keeps its recorded actions before
    the branch frame, so `counterfactual_label_frames` decides which of them also train on the new label.
    """
    where = f"dataset {source.dataset_name!r}, episode {source.episode_id!r}"
    if source.actions is None or not source.observed.all():
        raise ValueError(f"{where}: manipulation counterfactuals branch off fully observed episodes with actions")
    if not 0 <= start <= branch_frame < len(source):
        raise ValueError(f"{where}: need 0 <= start <= branch_frame < {len(source)}, got {start}, {branch_frame}")
    action = np.asarray(action, np.float32)
    if action.shape != source.actions.shape[1:]:
        raise ValueError(f"{where}, field action: the counterfactual action has shape {action.shape}, expected "
                         f"{source.actions.shape[1:]}")
    prefix = slice(start, branch_frame + 1)
    return Episode(
        episode_id=episode_id or f"{source.episode_id}/cf{start}-{branch_frame}-{counterfactual_index}",
        dataset_name=source.dataset_name,
        branch=Branch.COUNTERFACTUAL,
        images=list(source.images[prefix]),
        positions=source.positions[prefix],
        yaws=source.yaws[prefix],
        observed=np.ones(branch_frame + 1 - start, bool),
        instructions=(instruction,),
        waypoint_spacing=source.waypoint_spacing,
        file_path=source.file_path,
        source_episode_id=source.episode_id,
        source_start=source.source_start + start,
        branch_index=branch_frame - start,
        atomic_command=atomic_command,
        counterfactual_index=counterfactual_index,
        actions=np.concatenate([source.actions[start:branch_frame], action[None]]),
    )


def atomic_episode(source: Episode, *, start: int, end: int, command: str, episode_id: str | None = None,
                   future: int = 0) -> Episode:
    """Frames `source[start : end + 1]` (end inclusive) labeled with their atomic command, followed by up to
    `future` of the source's later poses as unobserved steps."""
    where = f"dataset {source.dataset_name!r}, episode {source.episode_id!r}"
    if not 0 <= start <= end < len(source) or future < 0:
        raise ValueError(f"{where}: need 0 <= start <= end < {len(source)} and future >= 0, got {start}, {end}, "
                         f"{future}")
    stop = min(end + 1 + future, len(source))
    sl = slice(start, stop)
    n = end + 1 - start
    return Episode(
        episode_id=episode_id or f"{source.episode_id}/atomic{start}-{end}",
        dataset_name=source.dataset_name,
        branch=Branch.ATOMIC,
        images=[*source.images[start: end + 1], *([b""] * (stop - end - 1))],
        positions=source.positions[sl],
        yaws=source.yaws[sl],
        observed=np.arange(stop - start) < n,
        instructions=(command,),
        waypoint_spacing=source.waypoint_spacing,
        file_path=source.file_path,
        source_episode_id=source.episode_id,
        source_start=source.source_start + start,
        atomic_command=command,
        actions=None if source.actions is None else source.actions[sl],
    )


def write_instruction_corpus(path: str | Path, splits: Mapping[str, Sequence[Episode]]) -> None:
    """`path`: every episode's first instruction, unique and sorted, one per line (a tokenizer corpus)."""
    texts = sorted({ep.instructions[0] for episodes in splits.values() for ep in episodes})
    Path(path).write_text("\n".join(texts) + "\n")


def write_episodes(
    data_dir: str | Path,
    name: str,
    splits: Mapping[str, Iterable[Episode]],
    *,
    version: str = "1.0.0",
    description: str = "",
    action_dim: int | None = None,
) -> Path:
    """Writes episodes as an RLDS dataset `data_dir/name/version` readable by `cast_jax.data.rlds`.

    Episode ids must be unique within a split. With `action_dim` every episode carries [N, action_dim] actions
    (manipulation), without it none does (navigation: the 1.0.0 records, byte for byte). The bytes depend on
    the episodes alone, not on the process (`canonical_records`). Returns the dataset directory.
    """
    import tensorflow_datasets as tfds

    def examples(split: str, episodes: Iterable[Episode]):
        seen: set[str] = set()
        for ep in episodes:
            if ep.episode_id in seen:
                raise ValueError(f"dataset {name!r}, split {split!r}: duplicate episode id {ep.episode_id!r}")
            dim = None if ep.actions is None else ep.actions.shape[1]
            if dim != action_dim:
                raise ValueError(f"dataset {name!r}, episode {ep.episode_id!r}, field action: "
                                 f"{'no actions' if dim is None else f'{dim}-D actions'}, but the dataset is written "
                                 f"with action_dim={action_dim}")
            seen.add(ep.episode_id)
            yield ep.episode_id, ep.to_example()

    builder = tfds.dataset_builders.store_as_tfds_dataset(
        name=name,
        version=version,
        features=episode_features(action_dim),
        split_datasets={split: examples(split, eps) for split, eps in splits.items()},
        data_dir=str(data_dir),
        description=description or f"CAST-schema {'navigation' if action_dim is None else 'manipulation'} episodes "
                                   f"(schema {SCHEMA_VERSION}).",
    )
    canonical_records(Path(builder.data_dir))
    return Path(builder.data_dir)


def canonical_records(folder: Path) -> None:
    """Rewrites every TFRecord file under `folder` with its examples serialized deterministically.

    TFDS serializes a tf.train.Example with SerializeToString(), whose order of the Example's feature map
    (upb's hash table) differs from process to process: the same episodes would be other bytes when written
    by another process (e.g. a resumed augmentation run). The sizes, hence dataset_info.json, do not change.
    """
    import tensorflow as tf

    from cast_jax.data.tfdata import untuned

    for path in sorted(folder.rglob("*.tfrecord-*")):
        tmp = path.with_name(path.name + ".tmp")
        with tf.io.TFRecordWriter(str(tmp)) as writer:
            for record in untuned(tf.data.TFRecordDataset(str(path))).as_numpy_iterator():
                writer.write(tf.train.Example.FromString(record).SerializeToString(deterministic=True))
        tmp.replace(path)
