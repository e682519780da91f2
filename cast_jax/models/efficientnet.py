"""EfficientNet-style image encoder with GroupNorm (no batch statistics: a sample never sees its batch).

Mobile inverted bottlenecks (MBConv: expand 1x1 -> depthwise kxk -> squeeze-excite -> project 1x1) in the
B0 layout, scaled by width and depth multipliers (B2 = 1.1 x 1.2). Trained from scratch; the parameter
tree is not meant to load the ImageNet checkpoints (those use BatchNorm).
"""

from __future__ import annotations

import dataclasses
import math

import flax.linen as nn
import jax
import jax.numpy as jnp

# (expand ratio, channels, repeats, stride, kernel) per stage of EfficientNet-B0.
B0_STAGES: tuple[tuple[int, int, int, int, int], ...] = (
    (1, 16, 1, 1, 3),
    (6, 24, 2, 2, 3),
    (6, 40, 2, 2, 5),
    (6, 80, 3, 2, 3),
    (6, 112, 3, 1, 5),
    (6, 192, 4, 2, 5),
    (6, 320, 1, 1, 3),
)
# Named sizes: (width multiplier, depth multiplier).
SIZES: dict[str, tuple[float, float]] = {"b0": (1.0, 1.0), "b1": (1.0, 1.1), "b2": (1.1, 1.2), "b3": (1.2, 1.4)}


@dataclasses.dataclass(frozen=True)
class EfficientNetConfig:
    """width/depth scale the B0 stages; channels are rounded to multiples of `divisor` (GroupNorm groups)."""

    width: float = 1.0
    depth: float = 1.0
    stem_channels: int = 32
    head_channels: int = 1280
    groups: int = 8
    divisor: int = 8
    se_ratio: float = 0.25

    @classmethod
    def named(cls, size: str, **overrides) -> EfficientNetConfig:
        if size not in SIZES:
            raise ValueError(f"unknown EfficientNet size {size!r}; expected one of {sorted(SIZES)}")
        width, depth = SIZES[size]
        return cls(width=width, depth=depth, **overrides)

    def channels(self, c: int) -> int:
        """Width-scaled channel count, a multiple of `divisor`, never below 90% of the scaled value."""
        scaled = c * self.width
        out = max(self.divisor, int(scaled + self.divisor / 2) // self.divisor * self.divisor)
        return out + self.divisor if out < 0.9 * scaled else out

    def repeats(self, r: int) -> int:
        return math.ceil(r * self.depth)


def _norm(groups: int, channels: int) -> nn.GroupNorm:
    return nn.GroupNorm(num_groups=math.gcd(groups, channels))


class MBConv(nn.Module):
    """[N, H, W, C_in] -> [N, H / stride, W / stride, C_out]."""

    out_channels: int
    expand: int
    kernel: int
    stride: int
    groups: int
    se_ratio: float

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        c_in = x.shape[-1]
        h = x
        if self.expand != 1:
            h = nn.Conv(c_in * self.expand, (1, 1), use_bias=False, name="expand")(h)
            h = nn.swish(_norm(self.groups, h.shape[-1])(h))
        c_mid = h.shape[-1]
        h = nn.Conv(c_mid, (self.kernel, self.kernel), strides=self.stride, feature_group_count=c_mid,
                    use_bias=False, name="depthwise")(h)
        h = nn.swish(_norm(self.groups, c_mid)(h))
        squeeze = h.mean(axis=(1, 2), keepdims=True)
        squeeze = nn.swish(nn.Conv(max(1, int(c_in * self.se_ratio)), (1, 1), name="se_reduce")(squeeze))
        h = h * nn.sigmoid(nn.Conv(c_mid, (1, 1), name="se_expand")(squeeze))
        h = nn.Conv(self.out_channels, (1, 1), use_bias=False, name="project")(h)
        h = _norm(self.groups, self.out_channels)(h)
        return x + h if self.stride == 1 and c_in == self.out_channels else h


class EfficientNet(nn.Module):
    """Images [N, H, W, 3] (normalized floats) -> pooled features [N, head_channels * width]."""

    config: EfficientNetConfig

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        cfg = self.config
        x = nn.Conv(cfg.channels(cfg.stem_channels), (3, 3), strides=2, use_bias=False, name="stem")(x)
        x = nn.swish(_norm(cfg.groups, x.shape[-1])(x))
        for s, (expand, channels, repeats, stride, kernel) in enumerate(B0_STAGES):
            for r in range(cfg.repeats(repeats)):
                x = MBConv(cfg.channels(channels), expand, kernel, stride if r == 0 else 1, cfg.groups, cfg.se_ratio,
                           name=f"stage{s}_block{r}")(x)
        x = nn.Conv(cfg.channels(cfg.head_channels), (1, 1), use_bias=False, name="head")(x)
        x = nn.swish(_norm(cfg.groups, x.shape[-1])(x))
        return jnp.mean(x, axis=(1, 2))
