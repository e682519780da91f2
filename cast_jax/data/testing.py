"""Small synthetic datasets whose pixels say which frame they are, so alignment can be checked exactly.

Every frame is a flat colour: channel 0 encodes `frame // 16`, channel 1 `frame % 16` and channel 2 the
trajectory number (mod 16), each as a level 16 * k + 8. Flat colours survive JPEG, resizing and any
crop, so `decode_frame_tag` recovers (trajectory, frame) from a decoded training image.
"""

from __future__ import annotations

import dataclasses
import pickle
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from cast_jax.data import schema

MAX_FRAMES = 256


def frame_image(traj_tag: int, frame: int, height: int, width: int) -> np.ndarray:
    """[height, width, 3] uint8 flat image tagged with (traj_tag % 16, frame)."""
    if not 0 <= frame < MAX_FRAMES:
        raise ValueError(f"frame tags cover 0..{MAX_FRAMES - 1}, got {frame}")
    levels = np.array([frame // 16, frame % 16, traj_tag % 16])
    return np.broadcast_to((levels * 16 + 8).astype(np.uint8), (height, width, 3)).copy()


def decode_frame_tag(image: np.ndarray) -> tuple[int, int]:
    """[..., H, W, 3] uint8 image -> (traj_tag, frame) read back from the mean colour."""
    levels = np.round((np.asarray(image, np.float64).reshape(-1, 3).mean(0) - 8) / 16).astype(int)
    levels = np.clip(levels, 0, 15)
    return int(levels[2]), int(levels[0] * 16 + levels[1])


@dataclasses.dataclass(frozen=True)
class GnmTrajectory:
    """The ground truth of one generated trajectory folder."""

    dataset_name: str
    name: str
    tag: int
    positions: np.ndarray  # [N, 2]
    yaws: np.ndarray  # [N]

    @property
    def episode_id(self) -> str:
        return f"{self.dataset_name}/{self.name}"


def random_walk(rng: np.random.Generator, num_frames: int, step: float) -> tuple[np.ndarray, np.ndarray]:
    """A smooth unicycle path: -> positions [N, 2], yaws [N] (both float64)."""
    yaws = rng.uniform(-np.pi, np.pi) + np.cumsum(rng.normal(0, 0.3, num_frames))
    speeds = step * rng.uniform(0.3, 1.3, num_frames)
    deltas = np.stack([np.cos(yaws), np.sin(yaws)], -1) * speeds[:, None]
    positions = rng.normal(0, 5, 2) + np.concatenate([np.zeros((1, 2)), np.cumsum(deltas[:-1], 0)])
    return positions, np.angle(np.exp(1j * yaws))  # yaw wrapped to (-pi, pi]


def write_gnm_folders(
    root: str | Path,
    trajectories: dict[str, Sequence[int]],
    *,
    image_size: tuple[int, int] = (32, 32),
    step: float = 0.2,
    seed: int = 0,
    yaw_column: bool = False,
) -> list[GnmTrajectory]:
    """Writes `root/<dataset>/<traj_k>/{0..N-1}.jpg + traj_data.pkl`.

    Args:
      trajectories: dataset name -> one frame count per trajectory.
      image_size: (height, width) of the JPEGs.
      step: mean metres per step of the walk.
      yaw_column: store yaw as (N, 1) (some GNM datasets do) instead of (N,).
    Returns: the ground truth, in writing order; `tag` numbers trajectories across datasets.
    """
    rng = np.random.default_rng(seed)
    out = []
    tag = 0
    for dataset_name, lengths in trajectories.items():
        for k, n in enumerate(lengths):
            traj_dir = Path(root) / dataset_name / f"traj_{k:03d}"
            traj_dir.mkdir(parents=True, exist_ok=True)
            positions, yaws = random_walk(rng, n, step)
            for i in range(n):
                (traj_dir / f"{i}.jpg").write_bytes(schema.encode_image(frame_image(tag, i, *image_size), "jpeg"))
            with (traj_dir / "traj_data.pkl").open("wb") as f:
                pickle.dump({"position": positions, "yaw": yaws[:, None] if yaw_column else yaws}, f)
            out.append(GnmTrajectory(dataset_name, traj_dir.name, tag, positions, yaws))
            tag += 1
    return out


def tagged_episode(
    dataset_name: str, episode_id: str, tag: int, num_frames: int, *, step: float = 0.2, seed: int = 0,
    instructions: Sequence[str] = (), image_size: tuple[int, int] = (32, 32),
) -> schema.Episode:
    """A hindsight episode with tagged frames and a random-walk path (for schema-level tests)."""
    positions, yaws = random_walk(np.random.default_rng(seed), num_frames, step)
    images = [schema.encode_image(frame_image(tag, i, *image_size)) for i in range(num_frames)]
    return schema.hindsight_episode(episode_id, dataset_name, images, positions, yaws, instructions, step)


def bridge_features(image_size: tuple[int, int] = (32, 32), action_dim: int = 7):
    """Bridge's published layout with its two cameras (`rlds.bridge_features`); another `action_dim` makes a
    malformed copy (for bad-input tests)."""
    from cast_jax.data.rlds import bridge_features as published

    return published(image_size, cameras=("image_0", "image_1"), action_dim=action_dim)


def bridge_episode(tag: int, actions: np.ndarray, instruction: str, image_size: tuple[int, int] = (32, 32)) -> dict:
    """One Bridge-format episode with tagged frames; `actions` [N, 7] (6 EE deltas + gripper)."""
    n = len(actions)
    steps = [
        {
            "observation": {
                "image_0": frame_image(tag, i, *image_size),
                "image_1": np.zeros((*image_size, 3), np.uint8),
                "state": np.zeros(7, np.float32),
            },
            "action": np.asarray(actions[i], np.float32),
            "language_instruction": instruction,
            "reward": np.float32(i == n - 1),
            "discount": np.float32(1.0),
            "is_first": i == 0,
            "is_last": i == n - 1,
            "is_terminal": i == n - 1,
        }
        for i in range(n)
    ]
    return {"steps": steps, "episode_metadata": {"file_path": f"raw/traj{tag}", "episode_id": np.int32(tag)}}


def write_bridge_dataset(
    data_dir: str | Path, episodes: Sequence[dict], *, name: str = "bridge_dataset",
    image_size: tuple[int, int] = (32, 32), action_dim: int = 7,
) -> Path:
    """Writes Bridge-format episodes (see `bridge_episode`) as an RLDS dataset; returns its directory."""
    import tensorflow_datasets as tfds

    builder = tfds.dataset_builders.store_as_tfds_dataset(
        name=name,
        version="1.0.0",
        features=bridge_features(image_size, action_dim),
        split_datasets={"train": [(f"ep{i}", ep) for i, ep in enumerate(episodes)]},
        data_dir=str(data_dir),
    )
    return Path(builder.data_dir)
