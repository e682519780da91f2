"""A cast_jax dataset written in the Open X-Embodiment RLDS conventions, which Octo's and OpenVLA's loaders read.

`OUT/NAME/VERSION` is a TFDS dataset (every split of the source) with, per episode (N observed steps, F later
poses; `cast_jax.interop.episodes` says how each field is derived, for each source layout)::

    steps[t]:
      observation/image     tfds Image   the encoded frame, as stored (Bridge: its primary camera)
      observation/state     [S] f32      CAST schema: world-frame (x, y, yaw); Bridge: the stored state
      action                [D] f32      navigation: robot-frame delta to the next pose, waypoint-spacing units
                                         (x fwd, y left); manipulation and Bridge: the stored action (7-D: 6
                                         end-effector deltas + gripper)
      language_instruction  str          CAST schema: the episode's labels in turn; Bridge: as stored
      reward                f32          CAST schema: 0 (a CAST episode has no task reward); Bridge: as stored
      discount              f32          CAST schema: 1; Bridge: as stored
      is_first, is_last     bool         step 0 / step N-1
      is_terminal           bool         CAST schema: False (a cut or branched ending is not a terminal state);
                                         Bridge: as stored
    episode_metadata:       CAST schema: its fields (episode_id, dataset_name, file_path, waypoint_spacing, branch,
                            instructions, source_episode_id, source_start, branch_index, atomic_command,
                            counterfactual_index) plus future_position [F, 2], future_yaw [F] and, manipulation,
                            future_action [F, D]; Bridge: its fields (file_path, episode_id)

So a manipulation export is read by cast_jax's own `bridge` standardizer too.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

import numpy as np

from cast_jax.interop.episodes import NAVIGATION, ExportEpisode, Layout, UnexportableError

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


def rlds_features(shape: tuple[int, int, int], encoding: str, layout: Layout = NAVIGATION) -> Any:
    """The tfds FeaturesDict of the module docstring for frames of `shape` stored as `encoding`."""
    import tensorflow_datasets as tfds

    scalar = lambda dtype: tfds.features.Scalar(dtype=dtype)
    step = tfds.features.FeaturesDict({
        "observation": tfds.features.FeaturesDict({
            "image": tfds.features.Image(shape=shape, dtype=np.uint8, encoding_format=encoding),
            "state": tfds.features.Tensor(shape=(layout.state_dim,), dtype=np.float32),
        }),
        "action": tfds.features.Tensor(shape=(layout.action_dim,), dtype=np.float32),
        "language_instruction": tfds.features.Text(),
        "reward": scalar(np.float32),
        "discount": scalar(np.float32),
        "is_first": scalar(np.bool_),
        "is_last": scalar(np.bool_),
        "is_terminal": scalar(np.bool_),
    })
    features = {"steps": tfds.features.Dataset(step)}
    metadata = layout.metadata_features()
    if metadata:
        features["episode_metadata"] = tfds.features.FeaturesDict(metadata)
    return tfds.features.FeaturesDict(features)


def rlds_example(episode: ExportEpisode, layout: Layout = NAVIGATION) -> dict[str, Any]:
    """The nested dict `rlds_features(..., layout).encode_example` takes."""
    n = len(episode)
    steps = [
        {
            "observation": {"image": episode.images[t], "state": episode.states[t]},
            "action": episode.actions[t],
            "language_instruction": episode.instructions[t],
            "reward": episode.rewards[t],
            "discount": episode.discounts[t],
            "is_first": t == 0,
            "is_last": t == n - 1,
            "is_terminal": bool(episode.terminals[t]),
        }
        for t in range(n)
    ]
    example = {"steps": steps}
    if layout.cast_schema:
        future = {"future_position": episode.future_positions, "future_yaw": episode.future_yaws}
        if layout.kind == "manipulation":
            future["future_action"] = episode.future_actions
        example["episode_metadata"] = {**episode.metadata, **future}
    elif episode.metadata:
        example["episode_metadata"] = episode.metadata
    return example


def write_rlds(
    out: Path, name: str, version: str, splits: Iterable[tuple[str, Iterable[ExportEpisode]]], *,
    description: str, on_episode: Callable[[], object] | None = None, layout: Layout = NAVIGATION,
) -> Path:
    """Writes `OUT/name/version` a shard at a time (EPISODES_PER_SHARD episodes in memory); returns that directory.

    `splits`: (split name, its episodes) in order; the first observed frame fixes the image feature's shape
    and encoding (UnexportableError naming the episode when a later frame differs). `on_episode()` runs after each;
    `layout`: the source's (`cast_jax.interop.episodes.Layout`), which sets the state, action and metadata features.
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
                features = rlds_features(shape, image_format(episode.images[0]), layout)
                info = tfds.core.DatasetInfo(builder=identity, features=features, description=description)
                writer = sequential_writer.SequentialWriter(info, EPISODES_PER_SHARD, overwrite=False)
            if split not in started:
                writer.initialize_splits([split])
                started.add(split)
            shapes = {image_shape(image) for image in episode.images}
            if shapes != {shape}:
                raise UnexportableError(f"episode {episode.name} (split {split}): frames of shape "
                                 f"{sorted(shapes - {shape})}; the dataset's are {shape} (an RLDS image feature has "
                                 "one shape)")
            batch.append(rlds_example(episode, layout))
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
