"""Fixtures shared by every test area."""

from __future__ import annotations

import pytest

from cast_jax.tokenizers.training import train_sentencepiece

CORPUS = [
    "move to the blue garbage bin",
    "move along the wall on the left",
    "turn left at the end of the hallway",
    "go past the red chair and stop",
    "follow the corridor to the door",
    "put the carrot in the pot",
    "move to the left of the pillar",
] * 20


@pytest.fixture(scope="session")
def spm_model_path(tmp_path_factory) -> str:
    """A tiny sentencepiece model with PaliGemma's special ids, trained on the spot."""
    return str(train_sentencepiece(CORPUS, tmp_path_factory.mktemp("spm") / "tiny.model", vocab_size=300))
