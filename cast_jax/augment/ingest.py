"""Finding and reading the source trajectories (GNM layout: ``src/<dataset>/<trajectory>/{0.jpg.., traj_data.pkl}``)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from cast_jax.data import schema
from cast_jax.data.spacing import waypoint_spacing
from cast_jax.errors import InputError
from data_pipelines.gnm.gnm_dataset_builder import BadTrajectoryError, image_paths, read_poses


class BadInputTrajectory(InputError, ValueError):
    """A source trajectory that cannot be read (its folder and the problem are in the message)."""


class NoTrajectoriesError(InputError, FileNotFoundError):
    """A source root without any trajectory folder."""


@dataclasses.dataclass(frozen=True)
class Trajectory:
    """One source trajectory, read in full: poses and the paths of its N frames."""

    id: str  # "<dataset>/<trajectory>", the key of every row made from it
    path: Path
    dataset: str
    spacing: float  # metres per step
    positions: np.ndarray  # [N, 2] float64
    yaws: np.ndarray  # [N] float64
    frames: tuple[Path, ...]  # N paths 0.jpg..N-1.jpg

    def __len__(self) -> int:
        return len(self.frames)

    def image(self, frame: int) -> bytes:
        return self.frames[frame].read_bytes()

    def episode(self) -> schema.Episode:
        """The whole trajectory as a fully observed episode, the source every output episode is cut from."""
        return schema.hindsight_episode(self.id, self.dataset, [p.read_bytes() for p in self.frames],
                                        self.positions, self.yaws, (), self.spacing, file_path=str(self.path))


def discover(src: Path) -> list[tuple[str, Path]]:
    """-> sorted (trajectory id, folder) of every folder two levels below `src`; an error if there is none."""
    if not src.is_dir():
        raise NoTrajectoriesError(f"--config.src={src}: not a folder (expected <src>/<dataset>/<trajectory>/)")
    found = sorted((f"{d.name}/{t.name}", t) for d in src.iterdir() if d.is_dir() and not d.name.startswith(".")
                   for t in d.iterdir() if t.is_dir() and not t.name.startswith("."))
    if not found:
        raise NoTrajectoriesError(f"--config.src={src}: no trajectory folders (expected "
                                  "<src>/<dataset>/<trajectory>/{0.jpg.., traj_data.pkl})")
    return found


def read(traj_id: str, path: Path) -> Trajectory:
    """Reads one trajectory folder; BadInputTrajectory names the folder and what is wrong."""
    dataset = path.parent.name
    try:
        positions, yaws = read_poses(path, dataset)
        frames = image_paths(path, dataset, len(positions))
        spacing = waypoint_spacing(dataset)
    except (BadTrajectoryError, KeyError) as e:
        raise BadInputTrajectory(f"trajectory {path}: {e}") from e
    if len(frames) < 2:
        raise BadInputTrajectory(f"trajectory {path}: {len(frames)} frames, expected at least 2")
    return Trajectory(traj_id, path, dataset, spacing, positions, yaws, tuple(frames))
