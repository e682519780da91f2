"""Per-step subtask and move labels in the Embodied Chain-of-Thought release layout, attached to episodes.

The release (`embodied_features_bridge.json`; the tabletop world writes `embodied_features.json` alike) is
one JSON object keyed by an episode's `episode_metadata/file_path`, then its `episode_id` as a string::

    {file_path: {"<episode_id>": {"reasoning": {"<step>": {"task", "plan", "subtask", "move", ...}},
                                  "features": {"move_primitive": [...], "gripper_position": [...], ...}}}}

Only `reasoning[step]["subtask"]` and `["move"]` are read: they are the manipulation atomic commands.
Every step 0..T-1 of an episode must be labeled, and nothing beyond: a partial label file is bad input,
never silently trained on.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Iterator, Mapping, Sequence
from typing import Any

import numpy as np
import tensorflow_datasets as tfds

from cast_jax import fs
from cast_jax.data import rlds, schema, tfdata
from cast_jax.data.config import DataSource
from cast_jax.errors import InputError

ACTION_DIM = 7  # Bridge: 3 Cartesian deltas, 3 rotation deltas, the gripper
LABEL_FIELDS: tuple[str, ...] = ("subtask", "move")

Labels = Mapping[str, Mapping[str, Any]]


class SubtaskLabelError(InputError, ValueError):
    """A label file that does not fit the episodes (names the episode, and the step where there is one)."""


@dataclasses.dataclass(frozen=True)
class LabeledEpisode:
    """One Bridge-layout episode of T steps with its per-step labels.

    Attributes:
      file_path, episode_id: the episode's `episode_metadata` (the label file's keys).
      instruction: the episode's task (`language_instruction` of step 0).
      images: [T] encoded frames (`observation/image_0`, as the Bridge standardizer reads them).
      actions: [T, 7] float32 Bridge actions.
      subtasks, moves: [T] labels of each step.
      states: [T, S] float32 `observation/state` (Bridge: x, y, z, roll, pitch, yaw, gripper), or None
        where the layout has none.
    """

    file_path: str
    episode_id: int
    instruction: str
    images: tuple[bytes, ...]
    actions: np.ndarray
    subtasks: tuple[str, ...]
    moves: tuple[str, ...]
    states: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.images)

    def labels(self, level: str) -> tuple[str, ...]:
        """The per-step labels of `level` ("subtask" or "move")."""
        if level not in LABEL_FIELDS:
            raise ValueError(f"label level {level!r}: expected one of {LABEL_FIELDS}")
        return self.subtasks if level == "subtask" else self.moves

    def episode(self, dataset_name: str) -> schema.Episode:
        """The whole episode in the CAST schema: its frames, actions and task; positions and yaws are the end
        effector's (state x, y and yaw; zeros without states), metres per step 1 (actions are metric)."""
        n = len(self)
        positions = np.zeros((n, 2)) if self.states is None else self.states[:, :2]
        yaws = np.zeros(n) if self.states is None else self.states[:, 5]
        return schema.hindsight_episode(f"{self.file_path}/{self.episode_id}", dataset_name, list(self.images),
                                        positions, yaws, (self.instruction,), 1.0, file_path=self.file_path,
                                        actions=self.actions)


def segments(labels: Sequence[str]) -> list[tuple[int, int, str]]:
    """(start, end inclusive, label) of every maximal run of equal consecutive labels, in order; the starts
    are the decision points."""
    out: list[tuple[int, int, str]] = []
    for t, label in enumerate(labels):
        if out and out[-1][2] == label:
            out[-1] = (out[-1][0], t, label)
        else:
            out.append((t, t, label))
    return out


def atomic_episodes(episode: LabeledEpisode, dataset_name: str,
                    levels: Sequence[str] = LABEL_FIELDS) -> list[schema.Episode]:
    """One atomic-branch episode per labeled segment of each level (its frames and actions, its label the
    instruction and atomic command): what a manipulation atomic policy trains on."""
    source = episode.episode(dataset_name)
    return [schema.atomic_episode(source, start=start, end=end, command=label,
                                  episode_id=f"{source.episode_id}/{level}{start}-{end}")
            for level in levels for start, end, label in segments(episode.labels(level))]


def write_atomic_dataset(sources: Sequence[DataSource], labels_path: str, data_dir: str, name: str,
                         levels: Sequence[str] = LABEL_FIELDS) -> str:
    """The atomic episodes (`atomic_episodes`) of Bridge-layout datasets as a CAST-schema RLDS dataset with
    7-D actions, `data_dir/name/1.0.0`, one split per source (named by its split); returns its folder."""
    splits = {source.split: (e for labeled in labeled_episodes(source, labels_path)
                             for e in atomic_episodes(labeled, name, levels)) for source in sources}
    return str(schema.write_episodes(data_dir, name, splits, action_dim=ACTION_DIM,
                                     description="Atomic subtask and move segments of Bridge-layout episodes."))


def read_labels(path: str) -> Labels:
    """The label file at `path` (local or remote), checked to be a JSON object keyed by file path."""
    try:
        labels = json.loads(fs.read_bytes(path))
    except json.JSONDecodeError as e:
        raise SubtaskLabelError(f"subtask file {path}: not JSON ({e})") from None
    if not isinstance(labels, dict):
        raise SubtaskLabelError(f"subtask file {path}: expected an object keyed by episode file path")
    return labels


def _where(file_path: str, episode_id: int) -> str:
    return f"episode {file_path!r} (episode_id {episode_id})"


def step_labels(labels: Labels, file_path: str, episode_id: int, num_steps: int) -> dict[str, tuple[str, ...]]:
    """{"subtask": [T], "move": [T]} of one episode of `num_steps` steps, or a SubtaskLabelError naming it."""
    where = _where(file_path, episode_id)
    episodes = labels.get(file_path)
    entry = episodes.get(str(episode_id)) if isinstance(episodes, Mapping) else None
    if not isinstance(entry, Mapping):
        raise SubtaskLabelError(f"{where}: no entry in the subtask file")
    reasoning = entry.get("reasoning")
    if not isinstance(reasoning, Mapping):
        raise SubtaskLabelError(f"{where}: the entry has no 'reasoning' steps")
    expected = [str(t) for t in range(num_steps)]
    if len(reasoning) != num_steps:
        missing = [t for t in expected if t not in reasoning]
        extra = sorted((k for k in reasoning if k not in expected), key=lambda k: (not k.isdigit(), len(k), k))
        first = missing[0] if missing else extra[0]  # numbered steps in numeric order
        raise SubtaskLabelError(f"{where}, step {first}: {len(reasoning)} labeled steps for the episode's "
                                f"{num_steps} steps")
    out: dict[str, list[str]] = {field: [] for field in LABEL_FIELDS}
    for t in expected:
        step = reasoning.get(t)
        if not isinstance(step, Mapping):
            raise SubtaskLabelError(f"{where}, step {t}: no labels")
        for field in LABEL_FIELDS:
            if not isinstance(step.get(field), str):
                raise SubtaskLabelError(f"{where}, step {t}: no {field!r} label")
            out[field].append(step[field])
    return {field: tuple(values) for field, values in out.items()}


def attach_labels(episode: Mapping[str, Any], labels: Labels) -> LabeledEpisode:
    """A raw Bridge-layout episode (numpy, steps stacked to [T, ...], images encoded) with its labels."""
    meta, steps = episode["episode_metadata"], episode["steps"]
    file_path, episode_id = meta["file_path"].decode(), int(meta["episode_id"])
    actions = np.asarray(steps["action"], np.float32)
    if actions.ndim != 2 or actions.shape[1] != ACTION_DIM:
        raise SubtaskLabelError(f"{_where(file_path, episode_id)}, step 0: actions of shape {actions.shape[1:]}, "
                                f"expected ({ACTION_DIM},) (Bridge's Cartesian and rotation deltas and gripper)")
    per_step = step_labels(labels, file_path, episode_id, len(actions))
    return LabeledEpisode(
        file_path=file_path, episode_id=episode_id, instruction=steps["language_instruction"][0].decode(),
        images=tuple(steps["observation"]["image_0" if "image_0" in steps["observation"] else "image"]),
        actions=actions,
        subtasks=per_step["subtask"], moves=per_step["move"],
        states=np.asarray(steps["observation"]["state"], np.float32) if "state" in steps["observation"] else None,
    )


def labeled_episodes(source: DataSource, labels_path: str) -> Iterator[LabeledEpisode]:
    """Every episode of `source` (a Bridge-layout RLDS dataset and split), in record order, with its labels."""
    labels = read_labels(labels_path)
    builder = rlds.open_builder(source)
    ds = rlds.read_episodes(builder, source.split, shuffle=False, seed=0, num_threads=1).map(rlds.stack_steps)
    for episode in tfds.as_numpy(tfdata.untuned(ds)):
        yield attach_labels(episode, labels)
