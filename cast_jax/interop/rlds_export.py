"""A cast_jax dataset written in the Open X-Embodiment RLDS conventions, which Octo's and OpenVLA's loaders read.

`OUT/NAME/VERSION` is a TFDS dataset (every split of the source) with, per episode (N observed steps, F later
poses; `cast_jax.interop.episodes` says how each field is derived)::

    steps[t]:
      observation/image     tfds Image   the encoded frame, as stored
      observation/state     [3] f32      world-frame (x, y, yaw)
      action                [2] f32      robot-frame delta to the next pose, waypoint-spacing units (x fwd, y left)
      language_instruction  str          the episode's labels in turn
      reward                f32          0 (a CAST episode has no task reward)
      discount              f32          1
      is_first, is_last     bool         step 0 / step N-1
      is_terminal           bool         False: a cut or branched ending is not a terminal state
    episode_metadata:       the CAST fields (episode_id, dataset_name, file_path, waypoint_spacing, branch,
                            instructions, source_episode_id, source_start, branch_index, atomic_command,
                            counterfactual_index) plus future_position [F, 2] and future_yaw [F]
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

import numpy as np

from cast_jax.interop.episodes import ExportEpisode, UnexportableError

EPISODES_PER_SHARD = 64


def image_format(encoded: bytes) -> str:
    """tfds' name of the encoding of `encoded` (JPEG or PNG, the two the CAST schema stores)."""
    if encoded.startswith(b"\x89PNG"):
        return "png"
    if encoded.startswith(b"\xff\xd8"):
        return "jpeg"
    raise ValueError("an observed frame is neither JPEG nor PNG")


def image_shape(encoded: bytes) -> tuple[int, int, int]:
    """(height, width, 3) from the image header (no decoding)."""
    import io

    from PIL import Image

    width, height = Image.open(io.BytesIO(encoded)).size
    return height, width, 3


def rlds_features(shape: tuple[int, int, int], encoding: str) -> Any:
    """The tfds FeaturesDict of the module docstring for frames of `shape` stored as `encoding`."""
    import tensorflow_datasets as tfds

    from cast_jax.data import schema

    cast_metadata = schema.episode_features()["episode_metadata"]
    scalar = lambda dtype: tfds.features.Scalar(dtype=dtype)
    step = tfds.features.FeaturesDict({
        "observation": tfds.features.FeaturesDict({
            "image": tfds.features.Image(shape=shape, dtype=np.uint8, encoding_format=encoding),
            "state": tfds.features.Tensor(shape=(3,), dtype=np.float32),
        }),
        "action": tfds.features.Tensor(shape=(2,), dtype=np.float32),
        "language_instruction": tfds.features.Text(),
        "reward": scalar(np.float32),
        "discount": scalar(np.float32),
        "is_first": scalar(np.bool_),
        "is_last": scalar(np.bool_),
        "is_terminal": scalar(np.bool_),
    })
    metadata = tfds.features.FeaturesDict({
        **dict(cast_metadata.items()),
        "future_position": tfds.features.Tensor(shape=(None, 2), dtype=np.float32),
        "future_yaw": tfds.features.Tensor(shape=(None,), dtype=np.float32),
    })
    return tfds.features.FeaturesDict({"steps": tfds.features.Dataset(step), "episode_metadata": metadata})


def rlds_example(episode: ExportEpisode) -> dict[str, Any]:
    """The nested dict `rlds_features(...).encode_example` takes."""
    n = len(episode)
    steps = [
        {
            "observation": {"image": episode.images[t], "state": episode.states[t]},
            "action": episode.actions[t],
            "language_instruction": episode.instructions[t],
            "reward": np.float32(0.0),
            "discount": np.float32(1.0),
            "is_first": t == 0,
            "is_last": t == n - 1,
            "is_terminal": False,
        }
        for t in range(n)
    ]
    metadata = {**episode.metadata, "future_position": episode.future_positions, "future_yaw": episode.future_yaws}
    return {"steps": steps, "episode_metadata": metadata}


def write_rlds(
    out: Path, name: str, version: str, splits: Iterable[tuple[str, Iterable[ExportEpisode]]], *,
    description: str, on_episode: Callable[[], object] | None = None,
) -> Path:
    """Writes `OUT/name/version` a shard at a time (EPISODES_PER_SHARD episodes in memory); returns that directory.

    `splits`: (split name, its episodes) in order; the first observed frame fixes the image feature's shape
    and encoding (UnexportableError naming the episode when a later frame differs). `on_episode()` runs after each.
    """
    import tensorflow_datasets as tfds
    from tensorflow_datasets.core import sequential_writer

    directory = out / name / version
    directory.mkdir(parents=True)
    writer = shape = None
    started: set[str] = set()
    for split, episodes in splits:
        batch: list[dict[str, Any]] = []
        for episode in episodes:
            if writer is None:
                shape = image_shape(episode.images[0])
                identity = tfds.core.DatasetIdentity(name=name, version=tfds.core.Version(version),
                                                     data_dir=str(directory), module_name=__name__)
                features = rlds_features(shape, image_format(episode.images[0]))
                info = tfds.core.DatasetInfo(builder=identity, features=features, description=description)
                writer = sequential_writer.SequentialWriter(info, EPISODES_PER_SHARD, overwrite=False)
            if split not in started:
                writer.initialize_splits([split])
                started.add(split)
            shapes = {image_shape(image) for image in episode.images}
            if shapes != {shape}:
                raise UnexportableError(f"episode {episode.metadata['episode_id']!r} (split {split}): frames of shape "
                                 f"{sorted(shapes - {shape})}; the dataset's are {shape} (an RLDS image feature has "
                                 "one shape)")
            batch.append(rlds_example(episode))
            if len(batch) == EPISODES_PER_SHARD:
                writer.add_examples({split: batch})  # one metadata write per shard, not per episode
                batch = []
            if on_episode is not None:
                on_episode()
        if batch:
            writer.add_examples({split: batch})
    if writer is None:
        raise UnexportableError("the source has no episodes to export")
    writer.close_all()
    return directory
