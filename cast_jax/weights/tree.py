"""Flat views of the parameter tree, and tensors that are read from disk only when asked for.

Paths are the tree's keys joined by "/" (``llm/layers/attn/q_einsum/w``), i.e. big_vision's npz keys
without the leading ``params/``.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping
from typing import Any

import jax
import numpy as np

from cast_jax.models.paligemma import PaliGemmaConfig, init_params

Shape = tuple[int, ...]


@dataclasses.dataclass(frozen=True)
class LazyTensor:
    """Shape and dtype known up front; `load()` reads the data (so strict checks cost no I/O)."""

    shape: Shape
    dtype: np.dtype
    load: Callable[[], np.ndarray]

    @property
    def nbytes(self) -> int:
        return int(np.prod(self.shape, dtype=np.int64)) * np.dtype(self.dtype).itemsize

    @classmethod
    def of(cls, array: Any) -> LazyTensor:
        """Wraps an in-memory (numpy or jax) array."""
        return cls(tuple(array.shape), np.dtype(array.dtype), lambda: np.asarray(array))


def flatten(tree: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """Nested dict -> {"a/b/c": leaf}, in the tree's own key order."""
    flat: dict[str, Any] = {}
    for key, value in tree.items():
        path = f"{prefix}{key}"
        if isinstance(value, Mapping):
            flat.update(flatten(value, f"{path}/"))
        else:
            flat[path] = value
    return flat


def unflatten(flat: Mapping[str, Any]) -> dict[str, Any]:
    """{"a/b/c": leaf} -> nested dict."""
    tree: dict[str, Any] = {}
    for path, value in flat.items():
        *parents, leaf = path.split("/")
        node = tree
        for p in parents:
            node = node.setdefault(p, {})
        node[leaf] = value
    return tree


def expected_shapes(config: PaliGemmaConfig) -> dict[str, Shape]:
    """Path -> shape of every parameter the model has (computed abstractly: no memory, no compute)."""
    abstract = jax.eval_shape(lambda: init_params(config, jax.random.key(0)))
    return {path: tuple(leaf.shape) for path, leaf in flatten(abstract).items()}
