"""Helpers shared by the data tests (fixtures live in conftest.py)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import tensorflow_datasets as tfds

from cast_jax.data import schema
from cast_jax.data.config import DataSource, FrameConfig, Normalization, PipelineConfig, TrajectoryConfig
from data_pipelines.gnm import gnm_dataset_builder as gnm

IMAGE = (32, 32)
GNM_LENGTHS = {"sim_office": [14, 20, 11, 17], "recon": [16, 12]}
CF_BRANCH_FRAME = 6
CF_START = 2


def build_gnm(manual_dir: Path, data_dir: Path, **config) -> tfds.core.DatasetBuilder:
    """Builds the GNM dataset programmatically (the same builder `tfds build` runs)."""
    cfg = gnm.GnmConfig(name="test", image_height=IMAGE[0], image_width=IMAGE[1], **config)
    builder = gnm.Gnm(config=cfg, data_dir=str(data_dir))
    builder.download_and_prepare(download_config=tfds.download.DownloadConfig(manual_dir=str(manual_dir)))
    return builder


def counterfactual_path(source: schema.Episode, b: int, horizon: int, turn: float) -> np.ndarray:
    """[H+1, 2] poses from the pose at b, curving by `turn` rad per step."""
    heading = source.yaws[b] + turn * np.arange(1, horizon + 1)
    steps = 0.2 * np.stack([np.cos(heading), np.sin(heading)], -1)
    return np.concatenate([source.positions[b : b + 1], source.positions[b] + np.cumsum(steps, 0)])


def pipeline_config(sources, tmp_path, **kwargs) -> PipelineConfig:
    defaults = dict(
        trajectory=TrajectoryConfig(horizon=8), frames=FrameConfig(image_size=IMAGE), batch_size=8,
        normalization=Normalization.NONE, shuffle_buffer=64, episode_buffer=4, num_threads=2,
        statistics_dir=str(tmp_path / "stats"),
    )
    defaults.update(kwargs)
    return PipelineConfig(sources=tuple(sources), **defaults)


def cast_source(data_dir, **kwargs) -> DataSource:
    return DataSource(name="cast_sim", data_dir=str(data_dir), **kwargs)


def hand_targets(positions: np.ndarray, yaws: np.ndarray, t: int, horizon: int, spacing: float):
    """The reference: next H deltas rotated into the robot frame at t, / spacing; and the step mask."""
    out = np.zeros((horizon, 2))
    mask = np.zeros(horizon, bool)
    c, s = np.cos(yaws[t]), np.sin(yaws[t])
    for k in range(horizon):
        if t + k + 1 < len(positions):
            dx, dy = positions[t + k + 1] - positions[t + k]
            out[k] = (c * dx + s * dy, -s * dx + c * dy)
            mask[k] = True
    return out / spacing, mask

