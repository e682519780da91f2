"""Action-target statistics (one pass, cached on disk) and the normalization they define.

Statistics are taken over exactly what the model predicts: every real step (action_mask True) of every
training frame's target chunk, pooled over the horizon, per dimension. Mean, std, min and max are exact
(Chan's parallel moments); p01/p99 and the clipped fractions come from a seeded uniform reservoir of at
most `reservoir_size` rows, so they are exact below that size and estimates above it.

The cache key hashes (a) the data: dataset name, version, config, split and, per file, its base name,
size and a digest of its first and last MiB (moving a dataset keeps the key; rewriting it changes it),
and (b) the transform spec (standardizer, horizon, counterfactual rule, spacing override, ...).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import os
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import numpy as np

from cast_jax.data.config import Normalization
from cast_jax.data.normalization import ActionNormalization

log = logging.getLogger(__name__)

STATS_VERSION = 1
_DIGEST_BYTES = 1 << 20


@dataclasses.dataclass(frozen=True)
class ActionStatistics:
    """Per-dimension statistics of D-dimensional action targets (arrays are [D] float64).

    clip_fraction maps a normalization name to the [D] fraction of values that fall outside [-1, 1]
    after that normalization (what the action tokenizer clips).
    """

    mean: np.ndarray
    std: np.ndarray
    min: np.ndarray
    max: np.ndarray
    p01: np.ndarray
    p99: np.ndarray
    count: int
    num_frames: int
    num_episodes: int
    frames_per_source: dict[str, int]
    clip_fraction: dict[str, np.ndarray]
    key: str = ""

    @property
    def dim(self) -> int:
        return len(self.mean)

    def normalization(self, mode: Normalization | str, unnormalized_dims: Sequence[int] = ()) -> ActionNormalization:
        """The affine map that `mode` derives from these statistics (see `normalization_of`)."""
        return normalization_of(self, mode, unnormalized_dims)

    def to_json(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        for k in ("mean", "std", "min", "max", "p01", "p99"):
            d[k] = np.asarray(d[k]).tolist()
        d["clip_fraction"] = {k: np.asarray(v).tolist() for k, v in self.clip_fraction.items()}
        return {"version": STATS_VERSION, **d}

    @classmethod
    def from_json(cls, d: Mapping[str, Any]) -> ActionStatistics:
        if d.get("version") != STATS_VERSION:
            raise ValueError(f"statistics version {d.get('version')} != {STATS_VERSION}")
        arrays = {k: np.asarray(d[k], np.float64) for k in ("mean", "std", "min", "max", "p01", "p99")}
        clip = {k: np.asarray(v, np.float64) for k, v in d["clip_fraction"].items()}
        clip.setdefault(Normalization.MINMAX.value, np.zeros_like(arrays["min"]))  # by definition; older files lack it
        return cls(
            **arrays,
            count=int(d["count"]),
            num_frames=int(d["num_frames"]),
            num_episodes=int(d["num_episodes"]),
            frames_per_source={str(k): int(v) for k, v in d["frames_per_source"].items()},
            clip_fraction=clip,
            key=str(d.get("key", "")),
        )


# ---------------------------------------------------------------------------------------------------
# Normalization maps derived from the statistics (cast_jax/data/normalization.py).


def degenerate_dims(stats: ActionStatistics, mode: Normalization, eps: float = 1e-6) -> np.ndarray:
    """[D] bool: dimensions whose spread is too small to divide by (constant actions, p01 == p99)."""
    if mode is Normalization.NORMAL:
        return stats.std < eps
    if mode is Normalization.BOUNDS:
        return (stats.p99 - stats.p01) < eps
    if mode is Normalization.MINMAX:
        return (stats.max - stats.min) < eps
    return np.zeros(stats.dim, bool)


def normalization_of(
    stats: ActionStatistics, mode: Normalization | str, unnormalized_dims: Sequence[int] = ()
) -> ActionNormalization:
    """The affine map that `mode` derives from `stats`.

    Masked dimensions get (0, 1). Degenerate dimensions are only centred (scale 1), so a constant
    action becomes exactly 0 instead of a division by ~0.
    """
    mode = Normalization(mode)
    d = stats.dim
    if mode is Normalization.NONE:
        center, scale = np.zeros(d), np.ones(d)
    elif mode is Normalization.NORMAL:
        center, scale = stats.mean.copy(), stats.std.copy()
    elif mode is Normalization.MINMAX:
        center, scale = (stats.max + stats.min) / 2, (stats.max - stats.min) / 2
    else:
        center, scale = (stats.p99 + stats.p01) / 2, (stats.p99 - stats.p01) / 2
    degenerate = degenerate_dims(stats, mode)
    scale[degenerate] = 1.0
    if len(unnormalized_dims):
        dims = np.asarray(unnormalized_dims)
        if dims.min() < 0 or dims.max() >= d:
            raise ValueError(f"unnormalized_dims {list(unnormalized_dims)} out of range for D={d}")
        center[dims], scale[dims] = 0.0, 1.0
    return ActionNormalization(mode, center, scale)


# ---------------------------------------------------------------------------------------------------
# One pass


class _Accumulator:
    """Streaming moments, extrema and a seeded reservoir of [N, D] rows."""

    def __init__(self, dim: int, reservoir_size: int, seed: int):
        self.n = 0
        self.mean = np.zeros(dim)
        self.m2 = np.zeros(dim)
        self.min = np.full(dim, np.inf)
        self.max = np.full(dim, -np.inf)
        self.reservoir = np.empty((reservoir_size, dim))
        self.rng = np.random.default_rng(seed)

    def add(self, rows: np.ndarray) -> None:
        m = len(rows)
        if m == 0:
            return
        rows = rows.astype(np.float64)
        b_mean = rows.mean(0)
        b_m2 = ((rows - b_mean) ** 2).sum(0)
        n = self.n + m
        delta = b_mean - self.mean
        self.mean = self.mean + delta * m / n
        self.m2 = self.m2 + b_m2 + delta**2 * self.n * m / n
        self.min = np.minimum(self.min, rows.min(0))
        self.max = np.maximum(self.max, rows.max(0))
        cap = len(self.reservoir)
        fill = min(max(cap - self.n, 0), m)
        self.reservoir[self.n : self.n + fill] = rows[:fill]
        if fill < m:  # Algorithm R: row i (global index g) replaces a random slot with probability cap / (g + 1)
            g = np.arange(self.n + fill, n)
            slots = (self.rng.random(len(g)) * (g + 1)).astype(np.int64)
            hit = slots < cap
            self.reservoir[slots[hit]] = rows[fill:][hit]
        self.n = n

    def sample(self) -> np.ndarray:
        return self.reservoir[: min(self.n, len(self.reservoir))]


def compute_statistics(
    chunks: Iterable[tuple[int, np.ndarray, np.ndarray]],
    *,
    dim: int,
    source_labels: Sequence[str],
    unnormalized_dims: Sequence[int] = (),
    reservoir_size: int = 1_000_000,
    seed: int = 0,
    key: str = "",
) -> ActionStatistics:
    """One pass over (source index, targets [N, H, D], mask [N, H]) per episode -> statistics."""
    acc = _Accumulator(dim, reservoir_size, seed)
    frames = dict.fromkeys(source_labels, 0)
    episodes = 0
    for source_index, targets, mask in chunks:
        if targets.shape[-1] != dim:
            raise ValueError(f"targets of dimension {targets.shape[-1]}, expected {dim}")
        acc.add(targets[mask.astype(bool)])
        frames[source_labels[source_index]] += len(targets)
        episodes += 1
    if acc.n == 0:
        raise ValueError(f"no training targets in {list(source_labels)}: cannot compute statistics")
    sample = acc.sample()
    std = np.sqrt(acc.m2 / acc.n)
    partial = ActionStatistics(
        mean=acc.mean, std=std, min=acc.min, max=acc.max,
        p01=np.quantile(sample, 0.01, axis=0), p99=np.quantile(sample, 0.99, axis=0),
        count=acc.n, num_frames=sum(frames.values()), num_episodes=episodes,
        frames_per_source=frames, clip_fraction={}, key=key,
    )
    clip = {}
    for mode in Normalization:
        normalized = normalization_of(partial, mode, unnormalized_dims).normalize(sample)
        clip[mode.value] = (np.abs(normalized) > 1 + 1e-6).mean(0)  # not float round-off
    for mode, name in ((Normalization.NORMAL, "std"), (Normalization.BOUNDS, "p99 - p01"),
                       (Normalization.MINMAX, "max - min")):
        bad = np.flatnonzero(degenerate_dims(partial, mode))
        if bad.size:
            log.warning("%s: dimensions %s have %s ~ 0; %s normalization only centres them",
                        list(source_labels), bad.tolist(), name, mode.value)
    return dataclasses.replace(partial, clip_fraction=clip)


# ---------------------------------------------------------------------------------------------------
# Cache


def file_fingerprint(path: str) -> dict[str, Any]:
    """Content-derived identity of one data file (independent of where it lives)."""
    import tensorflow as tf

    size = tf.io.gfile.stat(path).length
    h = hashlib.sha256()
    with tf.io.gfile.GFile(path, "rb") as f:
        h.update(f.read(_DIGEST_BYTES))
        if size > 2 * _DIGEST_BYTES:
            f.seek(size - _DIGEST_BYTES)
            h.update(f.read(_DIGEST_BYTES))
    return {"file": os.path.basename(path), "size": int(size), "sha256": h.hexdigest()}


def cache_key(data: Any, transform: Any) -> str:
    blob = json.dumps({"version": STATS_VERSION, "data": data, "transform": transform}, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:32]


def _cache_path(directory: str, key: str) -> str:
    return f"{os.path.expanduser(directory).rstrip('/')}/action_stats_{key}.json"


def load_cached(directory: str, key: str) -> ActionStatistics | None:
    import tensorflow as tf

    path = _cache_path(directory, key)
    if not tf.io.gfile.exists(path):
        return None
    with tf.io.gfile.GFile(path) as f:
        stats = ActionStatistics.from_json(json.load(f))
    log.info("loaded action statistics from %s", path)
    return stats


def save_cached(directory: str, stats: ActionStatistics) -> str:
    import tensorflow as tf

    path = _cache_path(directory, stats.key)
    tf.io.gfile.makedirs(os.path.dirname(path))
    tmp = f"{path}.tmp{os.getpid()}"
    with tf.io.gfile.GFile(tmp, "w") as f:
        json.dump(stats.to_json(), f, indent=1)
    tf.io.gfile.rename(tmp, path, overwrite=True)  # atomic: concurrent hosts never read half a file
    return path


def clip_report(stats: ActionStatistics, mode: Normalization | str) -> str:
    frac = stats.clip_fraction[Normalization(mode).value]
    per_dim = ", ".join(f"{100 * f:.2f}%" for f in frac)
    return f"targets outside [-1, 1] after {Normalization(mode).value} normalization, per dimension: {per_dim}"
