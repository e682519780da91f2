"""Fixtures for the augmentation tests: a few tiny generated trajectories, made once per session."""

from __future__ import annotations

from pathlib import Path

import pytest

from cast_jax.sim.generate import generate


@pytest.fixture(scope="session")
def trajectories(tmp_path_factory: pytest.TempPathFactory) -> list[Path]:
    """Three 32-pixel trajectories of 30-50 frames, one per world kind (long enough for 10-frame windows)."""
    out = tmp_path_factory.mktemp("augment_data")
    return generate(out / "data", num_trajectories=3, seed=11, image_size=32, min_frames=30, max_frames=50,
                    progress=False)
