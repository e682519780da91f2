"""The action-normalization map: one affine map per action dimension, x_norm = (x - center) / scale.

It is made from a dataset's statistics (`ActionStatistics.normalization`), applied by the input pipeline
(on TF tensors), undone by the tasks' metrics (on jax arrays) and by the policies (on numpy arrays), and
stored once in every checkpoint's metadata as ``{"action_normalization": {dataset: map.to_dict()}}``.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

import numpy as np

from cast_jax.data.config import Normalization


@dataclasses.dataclass(frozen=True, eq=False)
class ActionNormalization:
    """Attributes: mode (how center/scale were derived), center [D], scale [D] (float32, scale > 0)."""

    mode: Normalization
    center: np.ndarray
    scale: np.ndarray

    def __post_init__(self) -> None:
        center, scale = np.asarray(self.center, np.float32), np.asarray(self.scale, np.float32)
        if center.ndim != 1 or center.shape != scale.shape:
            raise ValueError(f"center and scale must both be [D], got {center.shape} and {scale.shape}")
        if not (scale > 0).all():
            raise ValueError(f"scale must be positive, got {scale.tolist()}")
        object.__setattr__(self, "mode", Normalization(self.mode))
        object.__setattr__(self, "center", center)
        object.__setattr__(self, "scale", scale)

    @classmethod
    def identity(cls, dim: int) -> ActionNormalization:
        return cls(Normalization.NONE, np.zeros(dim), np.ones(dim))

    @property
    def dim(self) -> int:
        return len(self.center)

    def normalize(self, x):
        """[..., D] raw -> normalized (numpy, TF or jax arrays alike)."""
        return (x - self.center) / self.scale

    def unnormalize(self, x):
        """[..., D] normalized -> raw (numpy, TF or jax arrays alike)."""
        return x * self.scale + self.center

    def __eq__(self, other: object) -> bool:
        return (isinstance(other, ActionNormalization) and self.mode == other.mode
                and np.array_equal(self.center, other.center) and np.array_equal(self.scale, other.scale))

    def to_dict(self) -> dict[str, Any]:
        return {"mode": self.mode.value, "center": self.center.tolist(), "scale": self.scale.tolist()}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> ActionNormalization:
        return cls(Normalization(d["mode"]), np.asarray(d["center"]), np.asarray(d["scale"]))


def maps_to_json(maps: Mapping[str, ActionNormalization]) -> dict[str, dict[str, Any]]:
    """{dataset name: map} -> JSON (insertion order = dataset_id order)."""
    return {name: m.to_dict() for name, m in maps.items()}


def maps_from_json(d: Mapping[str, Mapping[str, Any]]) -> dict[str, ActionNormalization]:
    return {name: ActionNormalization.from_dict(m) for name, m in d.items()}
