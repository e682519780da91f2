"""Generated trajectory folders as CAST-schema RLDS episodes, and the cached datasets built from them.

The one place where synthetic-world data becomes `cast_jax.data.schema` episodes: the trainer's
synthetic datasets and the demo's oracle-labeled one both read trajectories and write through here.
"""

from __future__ import annotations

import dataclasses
import shutil
from collections.abc import Callable, Iterable
from pathlib import Path

import numpy as np

from cast_jax.data import schema
from cast_jax.sim.constants import WAYPOINT_SPACING
from cast_jax.sim.generate import generate
from cast_jax.sim.scene import Scene, load_trajectory

DONE = "done"  # written last: a cache folder without it is an interrupted build


@dataclasses.dataclass(frozen=True)
class GeneratedTrajectory:
    """One folder written by `generate`, read once: scene, poses and encoded frames."""

    path: Path
    scene: Scene
    positions: np.ndarray  # (N, 2) float64, world frame (metres)
    yaws: np.ndarray  # (N,) float64 (radians)
    images: tuple[bytes, ...]  # N encoded JPEG frames

    @classmethod
    def from_dir(cls, traj_dir: str | Path) -> GeneratedTrajectory:
        """Read a trajectory folder (its pickle too: trusted folders only)."""
        traj_dir = Path(traj_dir)
        scene, positions, yaws = load_trajectory(traj_dir)
        yaws = np.asarray(yaws, np.float64).reshape(-1)
        images = tuple((traj_dir / f"{i}.jpg").read_bytes() for i in range(len(yaws)))
        return cls(traj_dir, scene, np.asarray(positions, np.float64), yaws, images)

    @property
    def dataset_name(self) -> str:
        return self.path.parent.name

    @property
    def id(self) -> str:
        """The name within its `generate` run, "<dataset>/<trajectory>" (e.g. "sim_office/s0_00003")."""
        return f"{self.dataset_name}/{self.path.name}"

    def __len__(self) -> int:
        return len(self.images)

    def episode(self, episode_id: str, instructions: Iterable[str] = (), *,
                window: tuple[int, int] | None = None) -> schema.Episode:
        """A hindsight episode of the whole trajectory, or of frames start..end (inclusive).

        A window records this trajectory as its source (`source_episode_id` is `id`, `source_start`
        is start); the whole trajectory is an original episode without a source.
        """
        if window is None:
            return schema.hindsight_episode(
                episode_id, self.dataset_name, self.images, self.positions, self.yaws, instructions,
                WAYPOINT_SPACING, file_path=str(self.path))
        start, end = window
        if not 0 <= start <= end < len(self):
            raise ValueError(f"trajectory {self.id}: window {window} outside frames 0..{len(self) - 1}")
        frames = slice(start, end + 1)
        return schema.hindsight_episode(
            episode_id, self.dataset_name, self.images[frames], self.positions[frames], self.yaws[frames],
            instructions, WAYPOINT_SPACING, file_path=str(self.path), source_episode_id=self.id,
            source_start=start)


def build_once(root: Path, build: Callable[[], None]) -> None:
    """Run `build` (which writes under `root`) unless a previous build completed.

    A folder without the DONE marker is a build that was interrupted: it is removed and redone.
    """
    if (root / DONE).is_file():
        return
    shutil.rmtree(root, ignore_errors=True)
    build()
    (root / DONE).write_text("ok\n")


def build_trajectory_dataset(root: Path, name: str, *, num_trajectories: int, val_trajectories: int, seed: int,
                             image_size: int, description: str = "") -> Path:
    """Unlabeled whole trajectories as the RLDS dataset `name` under `root` (built once; returns the data_dir).

    train is generated with `seed` and val with `seed + 1`, hence different worlds: validation frames are
    held out. Episode ids are "<split>/<dataset>/<trajectory>", in generation order; the generated folders
    are deleted once written (the episodes hold the frames).
    """
    data_dir = root / "tfds"

    def build() -> None:
        splits: dict[str, list[schema.Episode]] = {}
        for split, count, split_seed in (("train", num_trajectories, seed), ("val", val_trajectories, seed + 1)):
            dirs = generate(root / "raw" / split, count, split_seed, image_size=image_size, progress=False)
            trajectories = (GeneratedTrajectory.from_dir(d) for d in dirs)
            splits[split] = [t.episode(f"{split}/{t.id}") for t in trajectories]
        schema.write_episodes(data_dir, name, splits, description=description)
        shutil.rmtree(root / "raw")

    build_once(root, build)
    return data_dir
