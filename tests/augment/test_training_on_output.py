"""The pipeline's dataset trains a VLA as it is: `nav:tiny` through the real input pipeline (RLDS reader,
branch sources, mixture) reads and weights its hindsight, counterfactual and atomic episodes, and with
`nav:standard`'s mixture (hindsight only) reads the hindsight ones alone; the loss is finite and the
checkpoint is written."""

from __future__ import annotations

import math
from pathlib import Path

import ml_collections
import numpy as np
import pytest

from cast_jax.data.schema import BRANCH_NAMES
from cast_jax.policies.checkpoint import restore_meta
from cast_jax.tasks.base import build_task
from cast_jax.train import checkpoints, loop
from cast_jax.train.config_loading import config_from_args

pytestmark = pytest.mark.slow

DATASET = "cast_augmented"  # configs/augment.py's name
STEPS = 2
BATCHES = 12  # of the stream whose branches are counted


def _config(augmented: Path, root: Path, mixture: str | None = None) -> ml_collections.ConfigDict:
    """nav:tiny (the CAST mixture) on the pipeline's dataset, evaluated at its last step; with `mixture`, the
    branch weights of nav:<mixture> instead."""
    fields = {"workdir": root / "run", "cache_dir": root / "cache", "data.source": "rlds",
              "data.data_dir": augmented / "tfds", "data.datasets": DATASET, "data.shuffle_buffer": 64,
              "data.num_threads": 1, "num_steps": STEPS, "log_interval": 1, "save_interval": STEPS,
              "eval_interval": STEPS, "optimizer.warmup_steps": 0}
    config = config_from_args("nav:tiny", [(k, str(v)) for k, v in fields.items()])
    if mixture is not None:
        config.data.branch_weights = config_from_args(f"nav:{mixture}", []).data.branch_weights
    return config


def _branch_counts(config: ml_collections.ConfigDict) -> tuple[list[str], np.ndarray, np.ndarray]:
    """-> (the training stream's sources, their mixture probabilities, examples per branch in BATCHES batches)."""
    stream = build_task(config).train_stream(0, 1)
    counts = np.zeros(len(BRANCH_NAMES), int)
    for _, batch in zip(range(BATCHES), stream, strict=False):
        counts += np.bincount(np.asarray(batch.branch_id), minlength=len(BRANCH_NAMES))
    return stream.pipeline.dataset_names, stream.pipeline.mixture_probabilities, counts


def _train(config: ml_collections.ConfigDict) -> dict:
    """Trains; returns the checkpoint's metadata after checking the loss and the checkpoint."""
    summary = loop.train(config)
    assert summary["step"] == STEPS and math.isfinite(summary["metrics"]["loss"]), summary
    manager = checkpoints.make_manager(config.workdir, config.checkpoint)
    try:
        assert manager.all_steps() == [STEPS]
        return restore_meta(manager, STEPS)
    finally:
        manager.close()


def test_nav_tiny_reads_and_weights_every_branch(augmented: Path, tmp_path: Path) -> None:
    config = _config(augmented, tmp_path)
    names, probabilities, counts = _branch_counts(config)
    assert names == [f"{DATASET}/{branch}" for branch in BRANCH_NAMES]
    weights = np.array([config.data.branch_weights[b] for b in BRANCH_NAMES])
    np.testing.assert_allclose(probabilities, weights / weights.sum())
    # Seeded draws: each branch's share of the examples is near its probability (4 standard deviations).
    n = counts.sum()
    assert (np.abs(counts / n - probabilities) <= 4 * np.sqrt(probabilities * (1 - probabilities) / n)).all(), counts
    assert (counts > 0).all(), counts

    meta = _train(config)
    assert list(meta["task"]["action_normalization"]) == names
    frames = meta["task"]["statistics"]["groups"][DATASET]["frames_per_source"]
    assert sorted(frames) == sorted(names) and all(v > 0 for v in frames.values()), frames


def test_nav_standard_mixture_reads_the_hindsight_branch_alone(augmented: Path, tmp_path: Path) -> None:
    config = _config(augmented, tmp_path, "standard")
    names, probabilities, counts = _branch_counts(config)
    assert names == [f"{DATASET}/hindsight"] and probabilities.tolist() == [1.0]
    assert counts[BRANCH_NAMES.index("hindsight")] == counts.sum() > 0
    meta = _train(config)
    assert list(meta["task"]["action_normalization"]) == names
