"""TFDS builder: GNM-style trajectory folders -> CAST-schema RLDS episodes (hindsight branch, no labels).

    tfds build data_pipelines/gnm --manual_dir=/path/to/root --data_dir=/path/to/out [--config=img128]
    # any image size: --config='{"name": "img160x120", "image_height": 120, "image_width": 160}'

Input layout: `root/<dataset>/<traj>/{0.jpg, ..., N-1.jpg, traj_data.pkl}` where traj_data.pkl holds
`position` (N, 2) metres and `yaw` (N,) or (N, 1) radians, and image i belongs to pose i. The dataset
folder name selects the waypoint spacing (cast_jax.data.spacing; extend it with `root/waypoint_spacing.json`,
{"my_robot": 0.3}). A trajectory whose images and poses disagree is reported, never re-aligned: the build
fails naming the folder, or (config `on_bad_trajectory="skip"`) skips it with a warning and counts it.
Split: a trajectory is in `val` when a seeded hash of "<dataset>/<traj>" falls under `val_fraction`, so
the split is deterministic and does not move when trajectories are added.
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import logging
import pickle
from pathlib import Path

import numpy as np
import tensorflow_datasets as tfds

from cast_jax.data import schema, spacing

log = logging.getLogger(__name__)

SPACING_OVERRIDES_FILE = "waypoint_spacing.json"
POSES_FILE = "traj_data.pkl"


class BadTrajectoryError(ValueError):
    """A trajectory folder that cannot be turned into an aligned episode."""


@dataclasses.dataclass(eq=False)
class GnmConfig(tfds.core.BuilderConfig):
    """Build options.

    Attributes:
      image_height, image_width: every frame is resized to this size and re-encoded (frames already of
        that size and format are stored byte for byte).
      image_format: "jpeg" or "png".
      jpeg_quality: quality of re-encoded JPEGs.
      val_fraction: expected fraction of trajectories in the `val` split.
      split_seed: seed of the split hash.
      datasets: dataset folders to include (empty: all).
      on_bad_trajectory: "error" (default) or "skip".
    """

    image_height: int = 224
    image_width: int = 224
    image_format: str = "jpeg"
    jpeg_quality: int = 95
    val_fraction: float = 0.05
    split_seed: int = 0
    datasets: tuple[str, ...] = ()
    on_bad_trajectory: str = "error"


def _config(name: str, size: int) -> GnmConfig:
    return GnmConfig(name=name, image_height=size, image_width=size, description=f"{size}x{size} JPEG frames")


def is_val(dataset_name: str, traj_name: str, seed: int, val_fraction: float) -> bool:
    """Deterministic split membership of one trajectory."""
    digest = hashlib.sha256(f"{seed}:{dataset_name}/{traj_name}".encode()).digest()
    return int.from_bytes(digest[:8], "big") / 2**64 < val_fraction


def read_poses(traj_dir: Path, dataset_name: str) -> tuple[np.ndarray, np.ndarray]:
    """-> positions [N, 2], yaws [N] (float64).

    traj_data.pkl is a pickle: loading it can run arbitrary code, so only build from folders you trust.
    """
    where = f"dataset {dataset_name!r}, episode {traj_dir.name!r} ({traj_dir})"
    path = traj_dir / POSES_FILE
    if not path.is_file():
        raise BadTrajectoryError(f"{where}: missing {POSES_FILE}")
    try:
        with path.open("rb") as f:
            data = pickle.load(f)  # trusted input only, see the docstring
    except Exception as e:
        raise BadTrajectoryError(f"{where}, file {POSES_FILE}: unreadable ({e})") from e
    if not isinstance(data, dict) or "position" not in data or "yaw" not in data:
        raise BadTrajectoryError(f"{where}, file {POSES_FILE}: expected a dict with 'position' and 'yaw'")
    positions = np.asarray(data["position"], np.float64)
    yaws = np.asarray(data["yaw"], np.float64)
    if positions.ndim != 2 or positions.shape[1] != 2:
        raise BadTrajectoryError(f"{where}, field position: shape {positions.shape}, expected (N, 2)")
    if yaws.ndim == 2 and yaws.shape[1] == 1:
        yaws = yaws[:, 0]
    if yaws.shape != (positions.shape[0],):
        raise BadTrajectoryError(f"{where}, field yaw: shape {yaws.shape}, expected ({positions.shape[0]},)")
    for field, values in (("position", positions), ("yaw", yaws)):
        bad = np.flatnonzero(~np.isfinite(values.reshape(len(values), -1)).all(-1))
        if bad.size:
            raise BadTrajectoryError(f"{where}, field {field}: NaN or inf at steps {bad[:10].tolist()}")
    return positions, yaws


def image_paths(traj_dir: Path, dataset_name: str, num_poses: int) -> list[Path]:
    """The N frame paths 0.jpg..N-1.jpg, checked against the pose count."""
    where = f"dataset {dataset_name!r}, episode {traj_dir.name!r} ({traj_dir})"
    by_index: dict[int, Path] = {}
    for p in traj_dir.glob("*.jpg"):
        if p.stem.isdigit():
            by_index[int(p.stem)] = p
    if len(by_index) != num_poses:
        raise BadTrajectoryError(f"{where}, field image: {len(by_index)} images but {num_poses} poses")
    missing = [i for i in range(num_poses) if i not in by_index]
    if missing:
        raise BadTrajectoryError(f"{where}, field image: missing image {missing[0]}.jpg (images must be 0..N-1)")
    return [by_index[i] for i in range(num_poses)]


def load_frame(path: Path, height: int, width: int, fmt: str, quality: int) -> bytes:
    """Reads, resizes (bilinear) and encodes one frame; bytes pass through when nothing would change."""
    from PIL import Image

    raw = path.read_bytes()
    with Image.open(io.BytesIO(raw)) as img:
        if img.size == (width, height) and img.mode == "RGB" and img.format == fmt.upper():
            return raw
        img = img.convert("RGB")
        if img.size != (width, height):
            img = img.resize((width, height), Image.Resampling.BILINEAR)
        return schema.encode_image(np.asarray(img), fmt, quality)


def read_trajectory(
    traj_dir: Path, dataset_name: str, waypoint_spacing: float, config: GnmConfig
) -> schema.Episode:
    positions, yaws = read_poses(traj_dir, dataset_name)
    paths = image_paths(traj_dir, dataset_name, len(positions))
    images = [
        load_frame(p, config.image_height, config.image_width, config.image_format, config.jpeg_quality)
        for p in paths
    ]
    return schema.hindsight_episode(
        episode_id=f"{dataset_name}/{traj_dir.name}",
        dataset_name=dataset_name,
        images=images,
        positions=positions,
        yaws=yaws,
        instructions=(),
        waypoint_spacing=waypoint_spacing,
        file_path=str(traj_dir),
    )


class Gnm(tfds.core.GeneratorBasedBuilder):
    """GNM navigation trajectories in the CAST schema."""

    VERSION = tfds.core.Version("1.0.0")
    RELEASE_NOTES = {"1.0.0": "First release."}  # noqa: RUF012 (tfds class attribute)
    BUILDER_CONFIG_CLASS = GnmConfig
    BUILDER_CONFIGS = [_config("img224", 224), _config("img128", 128), _config("img96", 96)]  # noqa: RUF012
    DEFAULT_CONFIG_NAME = "img224"
    MANUAL_DOWNLOAD_INSTRUCTIONS = "Pass the root of the GNM trajectory folders as --manual_dir."

    def _info(self) -> tfds.core.DatasetInfo:
        return self.dataset_info_from_configs(
            features=schema.episode_features(),
            description=__doc__,
            supervised_keys=None,
        )

    def _split_generators(self, dl_manager: tfds.download.DownloadManager):
        config: GnmConfig = self.builder_config
        if config.on_bad_trajectory not in ("error", "skip"):
            raise ValueError(f"on_bad_trajectory must be 'error' or 'skip', got {config.on_bad_trajectory!r}")
        root = Path(dl_manager.manual_dir)
        overrides_file = root / SPACING_OVERRIDES_FILE
        overrides = spacing.load_overrides(overrides_file) if overrides_file.is_file() else {}
        dataset_dirs = sorted(p for p in root.iterdir() if p.is_dir())
        if config.datasets:
            found = {p.name for p in dataset_dirs}
            unknown = sorted(set(config.datasets) - found)
            if unknown:
                raise ValueError(f"datasets {unknown} not found under {root} (found {sorted(found)})")
            dataset_dirs = [p for p in dataset_dirs if p.name in config.datasets]
        trajs: dict[str, list[tuple[Path, str, float]]] = {"train": [], "val": []}
        for ds_dir in dataset_dirs:
            step = spacing.waypoint_spacing(ds_dir.name, overrides)  # unknown names fail here, by name
            for traj_dir in sorted(p for p in ds_dir.iterdir() if p.is_dir()):
                split = "val" if is_val(ds_dir.name, traj_dir.name, config.split_seed, config.val_fraction) else "train"
                trajs[split].append((traj_dir, ds_dir.name, step))
        if not trajs["train"] and not trajs["val"]:
            raise ValueError(f"no trajectory folders under {root}/<dataset>/<traj>")
        # tfds cannot write an empty split: a split without trajectories (e.g. val_fraction 0) is left out.
        return {split: self._generate_examples(items, split) for split, items in trajs.items() if items}

    def _generate_examples(self, items: list[tuple[Path, str, float]], split: str):
        config: GnmConfig = self.builder_config
        skipped = 0
        for traj_dir, dataset_name, step in items:
            try:
                episode = read_trajectory(traj_dir, dataset_name, step, config)
            except (BadTrajectoryError, ValueError) as e:
                if config.on_bad_trajectory == "error":
                    raise
                skipped += 1
                log.warning("skipping trajectory (%d skipped in %s so far): %s", skipped, split, e)
                continue
            yield episode.episode_id, episode.to_example()
        if skipped:
            log.warning("split %s: skipped %d of %d trajectories", split, skipped, len(items))
