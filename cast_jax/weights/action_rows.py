"""Fitting a checkpoint's token embedding to a vocabulary layout, adding rows for action tokens.

New rows (action bins, the <image> row, padding to a multiple of 128) are drawn, with a fixed seed, from a
Gaussian with the per-dimension mean and standard deviation of the pretrained rows. Their logits then
start on the scale of ordinary tokens' logits, and the rows differ from one another, so the bins can be told
apart from the first step (filling them all with one near-zero vector, as the CAST authors did, makes every
bin tie until training separates them).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from cast_jax.tokenizers.vocab import VocabLayout
from cast_jax.weights.errors import CheckpointError
from cast_jax.weights.tree import LazyTensor

_CHUNK_ROWS = 16_384  # statistics in float64 without a float64 copy of a 257k x 2048 table


def row_statistics(embedding: np.ndarray, num_rows: int) -> tuple[np.ndarray, np.ndarray]:
    """Per-dimension mean and standard deviation [D] (float64) of the first `num_rows` rows of [V, D]."""
    total = np.zeros(embedding.shape[1], np.float64)
    total_sq = np.zeros(embedding.shape[1], np.float64)
    for start in range(0, num_rows, _CHUNK_ROWS):
        chunk = embedding[start:min(start + _CHUNK_ROWS, num_rows)].astype(np.float64)
        total += chunk.sum(axis=0)
        total_sq += np.square(chunk).sum(axis=0)
    mean = total / num_rows
    return mean, np.sqrt(np.maximum(total_sq / num_rows - np.square(mean), 0.0))


def extend_rows(embedding: np.ndarray, num_rows: int, *, stat_rows: int, seed: int = 0) -> np.ndarray:
    """[R, D] -> [num_rows, D]: the first R rows kept, the rest drawn from the statistics of `stat_rows` rows."""
    kept, width = embedding.shape
    if num_rows < kept:
        raise ValueError(f"cannot extend {kept} rows to fewer ({num_rows})")
    mean, std = row_statistics(embedding, stat_rows)
    out = np.empty((num_rows, width), embedding.dtype)
    out[:kept] = embedding
    noise = np.random.default_rng(seed).standard_normal((num_rows - kept, width))
    out[kept:] = (mean + std * noise).astype(embedding.dtype)
    return out


@dataclasses.dataclass(frozen=True)
class VocabFit:
    """What happened to the embedding rows: kept [0, kept), new [kept, num_rows), dropped [kept, source_rows)."""

    source_rows: int
    kept: int
    num_rows: int

    def describe(self, layout: VocabLayout) -> list[str]:
        notes = []
        if self.num_rows > self.kept:
            notes.append(
                f"embedding rows [{self.kept}, {self.num_rows}) initialized from the statistics of the "
                f"{layout.base_size} pretrained rows ({layout.num_action_tokens} action tokens from id "
                f"{layout.first_action_id}, <image> = {layout.image_token_id}, padding to a multiple of "
                f"{layout.pad_multiple})"
            )
        if self.source_rows > self.kept:
            notes.append(f"embedding rows [{self.kept}, {self.source_rows}) of the checkpoint dropped (unused padding)")
        return notes


def fit_embedding(
    embedding: LazyTensor, layout: VocabLayout, *, meaningful_rows: int, source: str, seed: int = 0
) -> tuple[LazyTensor, VocabFit]:
    """Fits a checkpoint's [R, D] embedding to `layout.num_rows` rows.

    Args:
      embedding: the stored embedding (R rows).
      layout: the vocabulary the model is built for.
      meaningful_rows: how many leading stored rows are trained tokens (R for big_vision; for HF, up to the
        last action token, or the base vocabulary when it has none: the rest is <image> and padding).
      source: named in errors.

    Raises:
      CheckpointError: when the layout has fewer rows than the checkpoint's trained tokens, or fewer
        pretrained rows than the base vocabulary it declares.
    """
    rows, width = embedding.shape
    if meaningful_rows > layout.num_rows:
        raise CheckpointError(
            f"{source}: the vocabulary is smaller than the checkpoint's: the checkpoint has {meaningful_rows} "
            f"token rows, the layout (base {layout.base_size} + <image> + {layout.num_action_tokens} action "
            f"tokens) has {layout.num_rows}; pass the checkpoint's number of action tokens"
        )
    if meaningful_rows < layout.base_size:
        raise CheckpointError(
            f"{source}: the checkpoint has {meaningful_rows} token rows, fewer than the base vocabulary of "
            f"{layout.base_size} that the layout declares"
        )
    fit = VocabFit(source_rows=rows, kept=meaningful_rows, num_rows=layout.num_rows)
    if fit.kept == rows == fit.num_rows:
        return embedding, fit

    def load() -> np.ndarray:
        return extend_rows(embedding.load()[: fit.kept], fit.num_rows, stat_rows=layout.base_size, seed=seed)

    return LazyTensor((fit.num_rows, width), embedding.dtype, load), fit
