"""Fixtures for the manipulation data tests: a few tabletop demonstrations in the Bridge RLDS layout."""

from __future__ import annotations

from pathlib import Path

import pytest
import tensorflow as tf

from cast_jax.tabletop.dataset import write_dataset

tf.config.set_visible_devices([], "GPU")


@pytest.fixture(scope="session")
def tabletop_data(tmp_path_factory) -> Path:
    """3 train + 1 val episodes at 32 px: `tfds/tabletop/1.0.0`, `embodied_features.json`, `scenes.json`."""
    return write_dataset(tmp_path_factory.mktemp("tabletop") / "data", 3, val_episodes=1, seed=3, image_size=32)
