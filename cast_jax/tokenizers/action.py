"""Uniform-bin action tokenizer: normalized actions in [low, high] <-> action token ids.

Actions are chunks of shape [..., horizon, action_dim] (already normalized by the dataset statistics).
Tokens are laid out step-major, in one of two step orders:
  "step_major"          [x0, y0, x1, y1, ..., x_{H-1}, y_{H-1}], i.e. ``actions.reshape(..., H * D)``;
  "reverse_step_major"  [x_{H-1}, y_{H-1}, ..., x0, y0]: the far end of the chunk is decoded first.
Decoding is autoregressive, so the order decides what the first, unconditioned tokens must carry. In
forward order the first step of a smooth chunk is nearly the current motion and every later step is
nearly a copy of the one before; teacher forcing then rewards copying, and greedy decoding repeats a
first step chosen without looking (a policy that drives straight ahead whatever it is told). Reversed,
the first token is where the robot is heading at the end of the chunk: it depends on the image and
the instruction, and the nearer steps follow from it.
Works on numpy and jax arrays alike (the array module is taken from the input).
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

FORMAT_VERSION = 1
ORDERS: tuple[str, ...] = ("step_major", "reverse_step_major")


def _xp(x: Any):
    return jnp if isinstance(x, jax.Array) else np


@dataclasses.dataclass(frozen=True)
class BinActionTokenizer:
    """Maps each action value to one of `num_bins` equal-width bins over [low, high].

    Attributes:
      num_bins: number of bins = number of action tokens in the vocabulary.
      horizon: steps per action chunk (H).
      action_dim: values per step (D).
      first_token_id: vocabulary id of bin 0; bin i is `first_token_id + i`.
      low, high: the normalized action range; values outside are clipped (and should be counted by the
        data pipeline, since clipping loses information).
      order: the step order of the token sequence (`ORDERS`, see the module docstring).
    """

    num_bins: int
    horizon: int
    action_dim: int
    first_token_id: int
    low: float = -1.0
    high: float = 1.0
    order: str = "step_major"

    def __post_init__(self):
        if self.num_bins < 2:
            raise ValueError(f"num_bins must be >= 2, got {self.num_bins}")
        if self.horizon < 1 or self.action_dim < 1:
            raise ValueError(f"horizon and action_dim must be >= 1, got {self.horizon}, {self.action_dim}")
        if not self.high > self.low:
            raise ValueError(f"need high > low, got low={self.low} high={self.high}")
        if self.order not in ORDERS:
            raise ValueError(f"unknown action token order {self.order!r}; expected one of {ORDERS}")

    @property
    def num_tokens(self) -> int:
        """Tokens per action chunk (H * D)."""
        return self.horizon * self.action_dim

    @property
    def bin_width(self) -> float:
        return (self.high - self.low) / self.num_bins

    def bin_centers(self) -> np.ndarray:
        """[num_bins] float32: the value each token decodes to."""
        return (self.low + (np.arange(self.num_bins) + 0.5) * self.bin_width).astype(np.float32)

    def encode(self, actions):
        """[..., H, D] float -> [..., H*D] int32 token ids (values clipped to [low, high])."""
        xp = _xp(actions)
        expected = (self.horizon, self.action_dim)
        if tuple(actions.shape[-2:]) != expected:
            raise ValueError(f"actions must end in shape {expected} (horizon, action_dim), got {actions.shape}")
        x = xp.clip(xp.asarray(actions, dtype=xp.float32), self.low, self.high)
        bins = xp.floor((x - self.low) / self.bin_width).astype(xp.int32)
        bins = xp.clip(bins, 0, self.num_bins - 1)  # x == high lands in the last bin
        if self.order == "reverse_step_major":
            bins = xp.flip(bins, axis=-2)
        return bins.reshape(*actions.shape[:-2], self.num_tokens) + self.first_token_id

    def decode(self, tokens):
        """[..., H*D] int token ids -> (actions [..., H, D] float32, valid [..., H, D] bool).

        A token outside the action range (text, EOS, padding) is invalid: its value is NaN, never a
        silent zero, so a consumer that ignores `valid` fails loudly rather than driving straight.
        """
        xp = _xp(tokens)
        if tokens.shape[-1] != self.num_tokens:
            raise ValueError(f"expected {self.num_tokens} action tokens on the last axis, got {tokens.shape}")
        bins = xp.asarray(tokens, dtype=xp.int32) - self.first_token_id
        valid = (bins >= 0) & (bins < self.num_bins)
        values = self.low + (bins.astype(xp.float32) + 0.5) * self.bin_width
        values = xp.where(valid, values, xp.nan)
        shape = (*tokens.shape[:-1], self.horizon, self.action_dim)
        values, valid = values.reshape(shape), valid.reshape(shape)
        if self.order == "reverse_step_major":
            values, valid = xp.flip(values, axis=-2), xp.flip(valid, axis=-2)
        return values, valid

    def token_ids(self) -> np.ndarray:
        """int32 [num_bins], ascending: the tokens constrained decoding may emit (the action bins; a chunk has a
        fixed length, so EOS never needs to be chosen)."""
        return np.arange(self.first_token_id, self.first_token_id + self.num_bins, dtype=np.int32)

    def to_dict(self) -> dict[str, Any]:
        return {"format_version": FORMAT_VERSION, "type": "uniform_bins", **dataclasses.asdict(self)}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> BinActionTokenizer:
        if d.get("type", "uniform_bins") != "uniform_bins":
            raise ValueError(f"unsupported action tokenizer type {d.get('type')!r}")
        fields = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k: v for k, v in d.items() if k in fields})

    def save(self, path: str | Path) -> None:
        Path(path).write_text(json.dumps(self.to_dict(), indent=2) + "\n")

    @classmethod
    def load(cls, path: str | Path) -> BinActionTokenizer:
        return cls.from_dict(json.loads(Path(path).read_text()))
