"""Weighted mixing of sources (datasets, or branches of one dataset)."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import tensorflow as tf


def mixture_weights(weights: Sequence[float], sizes: Sequence[int] | None = None) -> np.ndarray:
    """Normalized sampling probabilities; with `sizes`, each weight is multiplied by its source's size."""
    w = np.asarray(weights, np.float64)
    if sizes is not None:
        w = w * np.asarray(sizes, np.float64)
    if w.ndim != 1 or not len(w) or (w < 0).any() or not w.sum() > 0:
        raise ValueError(f"mixture weights must be non-negative with a positive sum, got {w.tolist()}")
    return w / w.sum()


def mix(datasets: Sequence[tf.data.Dataset], probabilities: np.ndarray, *, seed: int, train: bool) -> tf.data.Dataset:
    """Training: each element drawn from source i with probability p_i. The sources must already be
    infinite (the pipeline repeats episodes before numbering them, so per-episode seeds keep advancing
    from one epoch to the next).

    Evaluation: every source once, round robin (one element of each source in turn, skipping exhausted
    ones) until all are exhausted: a deterministic full pass whose every batch covers every source while
    it lasts, with no source waiting for another to finish.
    """
    if len(datasets) == 1:
        return datasets[0]
    if not train:
        turns = tf.data.Dataset.range(len(datasets)).repeat()
        return tf.data.Dataset.choose_from_datasets(list(datasets), turns, stop_on_empty_dataset=False)
    return tf.data.Dataset.sample_from_datasets(
        list(datasets), weights=[float(p) for p in probabilities], seed=seed,
        stop_on_empty_dataset=False,
    )
