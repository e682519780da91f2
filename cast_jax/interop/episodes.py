"""A cast_jax dataset (the CAST branch schema, `cast_jax.data.schema`) read one episode at a time for export.

An exported episode keeps only the observed frames as steps (a step of RLDS or LeRobot is an observation);
nothing else is lost, the poses after the last frame travel with it. N observed steps, F later poses::

    images           N bytes      encoded frames, as stored (JPEG/PNG; never re-encoded)
    actions          [N, 2] f32   robot-frame delta from pose t to pose t+1 in waypoint-spacing units: the first
                                  step of the training target (`cast_jax.data.trajectory.navigation_targets`);
                                  0 where there is no next pose (the last frame of an episode without a tail)
    states           [N, 3] f32   world-frame (x, y, yaw), metres and radians
    instructions     N str        step t's instruction: the episode's non-blank labels in turn, labels[t % K] (""
                                  if K = 0), so every label is used and every step has one (the input pipeline
                                  draws one of the same candidates per frame)
    metadata         dict         the CAST `episode_metadata` fields, unchanged
    future_positions [F, 2] f32, future_yaws [F] f32: the unobserved poses after the last step (a counterfactual's
                                  atomic-policy poses, a window's tail), so chunks past the last step can be rebuilt
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator
from typing import Any

import numpy as np

from cast_jax.errors import InputError


class NotACastDatasetError(InputError, ValueError):
    """--src is a TFDS dataset, but not of the CAST schema."""


class UnexportableError(InputError, ValueError):
    """The source holds what the target format cannot represent (frames of several sizes, no episodes at all)."""


@dataclasses.dataclass(frozen=True, eq=False)
class ExportEpisode:
    """One episode as the exporters write it (module docstring for the fields and their shapes)."""

    images: list[bytes]
    actions: np.ndarray
    states: np.ndarray
    instructions: list[str]
    metadata: dict[str, Any]
    future_positions: np.ndarray
    future_yaws: np.ndarray

    def __len__(self) -> int:
        return len(self.images)


def step_instructions(labels: list[str], num_steps: int) -> list[str]:
    """An episode's labels -> one per step, the K non-blank ones in turn (blank ones are no instruction, as in
    `cast_jax.data.trajectory.sample_instructions`); "" everywhere when K = 0."""
    candidates = [label for label in labels if label.strip()]
    return [candidates[t % len(candidates)] if candidates else "" for t in range(num_steps)]


def _feature_paths(features: Any, prefix: str = "") -> set[str]:
    """Every leaf of a tfds FeaturesDict as "steps/observation/image"-style paths."""
    import tensorflow_datasets as tfds

    if isinstance(features, tfds.features.Dataset):
        return _feature_paths(features.feature, prefix)
    if isinstance(features, tfds.features.FeaturesDict):
        return set().union(*(_feature_paths(v, f"{prefix}{k}/") for k, v in features.items()))
    return {prefix.rstrip("/")}


def open_source(src: str) -> Any:
    """The tfds builder of the cast_jax dataset in `src` (the folder holding dataset_info.json).

    FileNotFoundError when there is no dataset there (naming the built datasets below it, if any);
    NotACastDatasetError when it is another layout (naming the CAST fields it lacks).
    """
    import tensorflow as tf
    import tensorflow_datasets as tfds

    from cast_jax.data import rlds, schema

    src = str(src).rstrip("/")
    if not tf.io.gfile.exists(f"{src}/dataset_info.json"):
        below = rlds.list_datasets(src) if tf.io.gfile.isdir(src) else []
        hint = f"; datasets below it: {', '.join(below)} (each in NAME[/CONFIG]/VERSION)" if below else ""
        raise FileNotFoundError(f"--src={src}: no dataset_info.json there; expected a built cast_jax dataset "
                                f"directory such as DATA_DIR/NAME/VERSION{hint}")
    builder = tfds.builder_from_directory(src)
    missing = sorted(_feature_paths(schema.episode_features()) - _feature_paths(builder.info.features))
    if missing:
        raise NotACastDatasetError(f"--src={src}: not a cast_jax dataset (the CAST branch schema, "
                                   f"cast_jax/data/schema.py); it lacks {', '.join(missing)}")
    return builder


def num_episodes(builder: Any) -> int:
    return sum(split.num_examples for split in builder.info.splits.values())


def _flatten(episode: dict[str, Any]) -> dict[str, Any]:
    """One raw episode (tf) -> its steps stacked, with the per-step navigation action added."""
    from cast_jax.data.rlds import stack_steps
    from cast_jax.data.trajectory import navigation_targets

    episode = stack_steps(episode)
    steps, meta = episode["steps"], episode["episode_metadata"]
    position, yaw = steps["observation"]["position"], steps["observation"]["yaw"]
    targets, _ = navigation_targets(position, yaw, meta["waypoint_spacing"], 1)
    return {"image": steps["observation"]["image"], "observed": steps["is_observed"], "position": position,
            "yaw": yaw, "action": targets[:, 0], "metadata": meta}


def _decode(value: Any) -> Any:
    if isinstance(value, bytes):
        return value.decode("utf-8")
    if isinstance(value, np.ndarray) and value.dtype == object:
        return [_decode(v) for v in value]
    return value.item() if isinstance(value, np.generic) else value


def export_episode(flat: dict[str, Any]) -> ExportEpisode:
    """The numpy form of `_flatten`'s output -> the exported episode (observed prefix as steps)."""
    n = int(np.count_nonzero(flat["observed"]))  # the schema observes a prefix
    metadata = {k: _decode(v) for k, v in flat["metadata"].items()}
    states = np.concatenate([flat["position"], flat["yaw"].reshape(-1, 1)], -1).astype(np.float32)
    return ExportEpisode(
        images=list(flat["image"][:n]),
        actions=np.asarray(flat["action"][:n], np.float32),
        states=states[:n],
        instructions=step_instructions(metadata["instructions"], n),
        metadata=metadata,
        future_positions=np.asarray(flat["position"][n:], np.float32).reshape(-1, 2),
        future_yaws=np.asarray(flat["yaw"][n:], np.float32).reshape(-1),
    )


def read_split(builder: Any, split: str) -> Iterator[ExportEpisode]:
    """The episodes of `split` in their stored order, one at a time (memory: a few episodes)."""
    import tensorflow_datasets as tfds

    ds = builder.as_dataset(split=split, shuffle_files=False, read_config=tfds.ReadConfig(try_autocache=False))
    for flat in ds.map(_flatten, num_parallel_calls=2, deterministic=True).prefetch(2).as_numpy_iterator():
        yield export_episode(flat)
