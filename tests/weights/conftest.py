"""Fixtures for the weight tests: a tiny big_vision checkpoint on disk."""

from __future__ import annotations

import pytest

from cast_jax.weights import save_npz
from tests.weights.helpers import random_params, tiny_config


@pytest.fixture(scope="module")
def npz_checkpoint(tmp_path_factory):
    """(path, config, params) of a random tiny PaliGemma saved as a big_vision .npz (no action tokens)."""
    config = tiny_config("gqa")
    params = random_params(config, seed=7)
    path = save_npz(params, config, tmp_path_factory.mktemp("npz") / "tiny.npz")
    return path, config, params
