"""A cast_jax dataset written as a LeRobot dataset, format v3.0 (what lerobot 0.4 reads; openpi trains from it).

Layout of OUT (paths and columns as lerobot's `LeRobotDataset(repo_id, root=OUT)` reads them)::

    meta/info.json                 codebase_version "v3.0", fps, totals, splits (episode ranges per source split),
                                   data_path, video_path null (frames are images in the tables), features
    meta/stats.json                min / max / mean / std / count of action, observation.state and
                                   observation.image (per channel, pixels in [0, 1], shape [3, 1, 1], from
                                   sampled frames and pixels: `stats_pixels`)
    meta/tasks.parquet             one row per distinct instruction: index = the instruction, column task_index
    meta/episodes/chunk-000/file-000.parquet
                                   one row per episode: episode_index, tasks, length, data/chunk_index,
                                   data/file_index, dataset_from_index, dataset_to_index, meta/episodes/*, and the
                                   source's episode fields as cast/<field> (CAST schema: branch, instructions,
                                   branch_index, ...; the later steps as cast/future_position [F*2],
                                   cast/future_yaw [F] and, manipulation, cast/future_action [F*D]; Bridge:
                                   file_path, episode_id)
    data/chunk-CCC/file-FFF.parquet
                                   one row per observed frame (N per episode, `cast_jax.interop.episodes`):
                                   observation.image {bytes, path} (the encoded frame as stored),
                                   observation.state [S] f32 (CAST schema: x, y, yaw; Bridge: the stored state),
                                   action [D] f32 (navigation: robot-frame delta to the next pose, waypoint-spacing
                                   units; manipulation and Bridge: the stored action), timestamp (frame_index /
                                   fps), frame_index, episode_index, index (global), task_index; no rewards (a
                                   Bridge source's stay in its RLDS export)

Episodes are appended to the current data file (one row group each) until it passes DATA_FILE_MB, then a new
file starts; CHUNK_SIZE files per chunk folder. Memory holds one episode, one small metadata row per episode
(written at the end) and the statistics' running sums.
"""

from __future__ import annotations

import dataclasses
import io
import json
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

import numpy as np

from cast_jax.interop.episodes import NAVIGATION, ExportEpisode, Layout, UnexportableError
from cast_jax.interop.rlds_export import image_shape

CODEBASE_VERSION = "v3.0"
CHUNK_SIZE = 1000  # files per chunk folder, lerobot's default
DATA_FILE_MB = 100  # lerobot's default size of a data file
VIDEO_FILE_MB = 200  # lerobot's default (no videos here: info.json states it all the same)
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
STATS_FRAMES = 8  # frames per episode in the image statistics
STATS_STRIDE = 4  # every 4th pixel in each direction
IMAGE = "observation.image"
STATE = "observation.state"
ACTION = "action"


def lerobot_features(shape: tuple[int, int, int], layout: Layout = NAVIGATION) -> dict[str, dict[str, Any]]:
    """info.json's `features` for frames of `shape` [H, W, 3]; the data tables' columns are in this order."""
    scalar = lambda dtype: {"dtype": dtype, "shape": [1], "names": None}
    names = lambda n: None if n is None else list(n)
    return {
        IMAGE: {"dtype": "image", "shape": list(shape), "names": ["height", "width", "channel"]},
        STATE: {"dtype": "float32", "shape": [layout.state_dim], "names": names(layout.state_names)},
        ACTION: {"dtype": "float32", "shape": [layout.action_dim], "names": names(layout.action_names)},
        "timestamp": scalar("float32"),
        "frame_index": scalar("int64"),
        "episode_index": scalar("int64"),
        "index": scalar("int64"),
        "task_index": scalar("int64"),
    }


def _data_schema(layout: Layout = NAVIGATION) -> Any:
    import pyarrow as pa

    vector = lambda n: pa.list_(pa.float32(), n)  # what lerobot's Sequence(length=n) feature casts to
    return pa.schema([
        (IMAGE, pa.struct([("bytes", pa.binary()), ("path", pa.string())])),
        (STATE, vector(layout.state_dim)), (ACTION, vector(layout.action_dim)), ("timestamp", pa.float32()),
        ("frame_index", pa.int64()), ("episode_index", pa.int64()), ("index", pa.int64()), ("task_index", pa.int64()),
    ])


def episode_table(episode: ExportEpisode, episode_index: int, first_index: int, task_index: dict[str, int],
                  fps: int, layout: Layout = NAVIGATION) -> Any:
    """One episode's N frames as a pyarrow table of `_data_schema()`; `task_index` gains any new instruction."""
    import pyarrow as pa

    n = len(episode)
    for task in episode.instructions:
        task_index.setdefault(task, len(task_index))
    frames = np.arange(n)
    columns = [
        [{"bytes": image, "path": None} for image in episode.images],
        list(episode.states), list(episode.actions), (frames / fps).astype(np.float32), frames,
        np.full(n, episode_index), first_index + frames, [task_index[t] for t in episode.instructions],
    ]
    schema = _data_schema(layout)
    return pa.Table.from_arrays([pa.array(c, type=f.type) for c, f in zip(columns, schema, strict=True)],
                                schema=schema)


@dataclasses.dataclass
class RunningStats:
    """min / max / mean / std / count over rows of [n, D] arrays, accumulated one batch at a time."""

    dim: int
    count: int = 0

    def __post_init__(self):
        self.sum = np.zeros(self.dim)
        self.sum_sq = np.zeros(self.dim)
        self.min = np.full(self.dim, np.inf)
        self.max = np.full(self.dim, -np.inf)

    def add(self, rows: np.ndarray) -> None:
        rows = np.asarray(rows, np.float64).reshape(-1, self.dim)
        self.count += len(rows)
        self.sum += rows.sum(0)
        self.sum_sq += (rows**2).sum(0)
        self.min = np.minimum(self.min, rows.min(0, initial=np.inf))
        self.max = np.maximum(self.max, rows.max(0, initial=-np.inf))

    def as_json(self, shape: tuple[int, ...]) -> dict[str, list]:
        """Each statistic reshaped to `shape` (lerobot: [D] for vectors, [3, 1, 1] for images)."""
        mean = self.sum / max(self.count, 1)
        std = np.sqrt(np.maximum(self.sum_sq / max(self.count, 1) - mean**2, 0.0))
        stats = {"min": self.min, "max": self.max, "mean": mean, "std": std}
        return {**{k: v.reshape(shape).tolist() for k, v in stats.items()}, "count": [self.count]}


def stats_pixels(images: list[bytes]) -> np.ndarray:
    """An episode's frames -> [P, 3] pixels in [0, 1] for the image statistics: up to STATS_FRAMES frames evenly
    spaced, every STATS_STRIDE-th pixel of each (decoding every full frame would dominate the export; lerobot
    itself estimates image statistics from sampled, downscaled frames)."""
    from PIL import Image

    picked = np.unique(np.linspace(0, len(images) - 1, min(len(images), STATS_FRAMES)).round().astype(int))
    frames = [np.asarray(Image.open(io.BytesIO(images[i])).convert("RGB"))[::STATS_STRIDE, ::STATS_STRIDE]
              for i in picked]
    return np.concatenate([f.reshape(-1, 3) for f in frames]).astype(np.float64) / 255.0


def _episode_row(episode: ExportEpisode, episode_index: int, first_index: int, file: tuple[int, int],
                 layout: Layout = NAVIGATION) -> dict:
    cast = {f"cast/{k}": v for k, v in episode.metadata.items()}
    if layout.cast_schema:
        cast["cast/future_position"] = episode.future_positions.reshape(-1).tolist()
        cast["cast/future_yaw"] = episode.future_yaws.tolist()
    if layout.kind == "manipulation":
        cast["cast/future_action"] = episode.future_actions.reshape(-1).tolist()
    return {
        "episode_index": episode_index, "tasks": sorted(set(episode.instructions)), "length": len(episode),
        "data/chunk_index": file[0], "data/file_index": file[1],
        "dataset_from_index": first_index, "dataset_to_index": first_index + len(episode),
        "meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0, **cast,
    }


def write_lerobot(out: Path, splits: Iterable[tuple[str, Iterable[ExportEpisode]]], *, fps: int,
                  on_episode: Callable[[], object] | None = None, layout: Layout = NAVIGATION) -> Path:
    """Writes the LeRobot v3.0 dataset of the module docstring into `out` (an empty folder); returns `out`.

    `layout`: the source's (`cast_jax.interop.episodes.Layout`), which sets the state and action features.
    UnexportableError naming the episode when its frames differ in shape from the first one's (one image feature).
    """
    import pandas as pd
    import pyarrow as pa
    import pyarrow.parquet as pq

    task_index: dict[str, int] = {}
    rows: list[dict[str, Any]] = []
    split_ranges: dict[str, str] = {}
    stats = {STATE: RunningStats(layout.state_dim), ACTION: RunningStats(layout.action_dim), IMAGE: RunningStats(3)}
    shape = writer = path = None
    file = (0, 0)
    total = 0
    for split, episodes in splits:
        first_episode = len(rows)
        for episode in episodes:
            where = f"episode {episode.name} (split {split})"
            shape = shape or image_shape(episode.images[0])
            if {image_shape(image) for image in episode.images} != {shape}:
                raise UnexportableError(f"{where}: its frames are not all {shape} (LeRobot's image feature has one "
                                        "shape)")
            if writer is not None and path.stat().st_size > DATA_FILE_MB * 2**20:
                writer.close()
                writer = None
                file = (file[0] + (file[1] + 1) // CHUNK_SIZE, (file[1] + 1) % CHUNK_SIZE)
            if writer is None:
                path = out / DATA_PATH.format(chunk_index=file[0], file_index=file[1])
                path.parent.mkdir(parents=True, exist_ok=True)
                writer = pq.ParquetWriter(path, _data_schema(layout))
            writer.write_table(episode_table(episode, len(rows), total, task_index, fps, layout))
            rows.append(_episode_row(episode, len(rows), total, file, layout))
            total += len(episode)
            stats[STATE].add(episode.states)
            stats[ACTION].add(episode.actions)
            stats[IMAGE].add(stats_pixels(episode.images))
            if on_episode is not None:
                on_episode()
        split_ranges[split] = f"{first_episode}:{len(rows)}"
    if writer is None:
        raise UnexportableError("the source has no episodes to export")
    writer.close()
    episodes_path = out / EPISODES_PATH.format(chunk_index=0, file_index=0)
    episodes_path.parent.mkdir(parents=True)
    pq.write_table(pa.Table.from_pylist(rows), episodes_path)
    tasks = pd.DataFrame({"task_index": list(task_index.values())}, index=list(task_index))
    tasks.to_parquet(out / "meta" / "tasks.parquet")
    json_stats = {STATE: stats[STATE].as_json((layout.state_dim,)), ACTION: stats[ACTION].as_json((layout.action_dim,)),
                  IMAGE: stats[IMAGE].as_json((3, 1, 1))}
    (out / "meta" / "stats.json").write_text(json.dumps(json_stats, indent=2) + "\n")
    info = {
        "codebase_version": CODEBASE_VERSION, "robot_type": None, "total_episodes": len(rows), "total_frames": total,
        "total_tasks": len(task_index), "chunks_size": CHUNK_SIZE, "data_files_size_in_mb": DATA_FILE_MB,
        "video_files_size_in_mb": VIDEO_FILE_MB, "fps": fps, "splits": split_ranges, "data_path": DATA_PATH,
        "video_path": None, "features": lerobot_features(shape, layout),
    }
    (out / "meta" / "info.json").write_text(json.dumps(info, indent=4) + "\n")
    return out
