"""EfficientNet-style image encoder with GroupNorm (no batch statistics: a sample never sees its batch).

Mobile inverted bottlenecks (MBConv: expand 1x1 -> depthwise kxk -> squeeze-excite -> project 1x1) in the
B0 layout, scaled by width and depth multipliers (B2 = 1.1 x 1.2). Trained from scratch; the parameter
tree is not meant to load the ImageNet checkpoints (those use BatchNorm).

The depthwise convolution is computed as a sum of k x k shifted, strided slices, each scaled by its tap's
per-channel weight (`DepthwiseConv`): the same function and parameters as `nn.Conv(feature_group_count=C)`,
equal up to float rounding. XLA's CPU backend runs grouped convolutions, and above all their gradients,
one to two orders of magnitude slower than these elementwise taps. Likewise the 1 x 1 convolutions are
matmuls over the channels (`PointwiseConv`, nn.Conv's parameters): XLA computes a 1 x 1 convolution's kernel
gradient as a convolution whose window is the whole image, after transposing both activations: close to
half of a training step's op time on a CPU.
"""

from __future__ import annotations

import dataclasses
import functools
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


def same_padding(size: int, kernel: int, stride: int) -> tuple[int, tuple[int, int]]:
    """(output size, (low, high) padding) of a "SAME" convolution along one axis (XLA's rule)."""
    out = -(-size // stride)
    total = max((out - 1) * stride + kernel - size, 0)
    return out, (total // 2, total - total // 2)


def _taps(x: jax.Array, kernel: jax.Array, out_h: int, out_w: int, stride: int, offset: tuple[int, int] = (0, 0)
          ) -> jax.Array:
    """sum over (i, j) of x[:, offset + (i, j) + stride * (y, x)] * kernel[i, j]: x [N, H, W, C], kernel [k, k, C]."""
    n, c, k = x.shape[0], x.shape[-1], kernel.shape[0]
    out = None
    for i in range(k):
        for j in range(k):
            a, b = offset[0] + i, offset[1] + j
            tap = jax.lax.slice(x, (0, a, b, 0), (n, a + (out_h - 1) * stride + 1, b + (out_w - 1) * stride + 1, c),
                                (1, stride, stride, 1))
            out = tap * kernel[i, j] if out is None else out + tap * kernel[i, j]
    return out


def _padded(x: jax.Array, k: int, stride: int) -> tuple[jax.Array, int, int, tuple[int, int], tuple[int, int]]:
    out_h, pad_h = same_padding(x.shape[1], k, stride)
    out_w, pad_w = same_padding(x.shape[2], k, stride)
    return jnp.pad(x, ((0, 0), pad_h, pad_w, (0, 0))), out_h, out_w, pad_h, pad_w


@functools.partial(jax.custom_vjp, nondiff_argnums=(2,))
def depthwise_conv(x: jax.Array, kernel: jax.Array, stride: int) -> jax.Array:
    """"SAME" depthwise convolution, x [N, H, W, C], kernel [k, k, C] -> [N, H / stride, W / stride, C]
    (`lax.conv_general_dilated` with feature_group_count=C), as k * k shifted taps; the gradients are taps too."""
    padded, out_h, out_w, _, _ = _padded(x, kernel.shape[0], stride)
    return _taps(padded, kernel, out_h, out_w, stride)


def _depthwise_fwd(x, kernel, stride):
    padded, out_h, out_w, _, _ = _padded(x, kernel.shape[0], stride)
    return _taps(padded, kernel, out_h, out_w, stride), (x, kernel)


def _depthwise_bwd(stride, residuals, g):
    x, kernel = residuals
    k = kernel.shape[0]
    padded, out_h, out_w, pad_h, pad_w = _padded(x, k, stride)
    n, c = x.shape[0], x.shape[-1]
    grad_kernel = jnp.stack([jnp.stack([
        jnp.sum(jax.lax.slice(padded, (0, i, j, 0), (n, i + (out_h - 1) * stride + 1, j + (out_w - 1) * stride + 1, c),
                              (1, stride, stride, 1)) * g, axis=(0, 1, 2))
        for j in range(k)]) for i in range(k)])
    # d x: the cotangent dilated by the stride and padded by k - 1, correlated with the flipped kernel.
    hp, wp = padded.shape[1:3]
    zero = jnp.zeros((), g.dtype)
    dilated = jax.lax.pad(g, zero, ((0, 0, 0), (k - 1, hp - (out_h - 1) * stride - 1, stride - 1),
                                    (k - 1, wp - (out_w - 1) * stride - 1, stride - 1), (0, 0, 0)))
    grad_x = _taps(dilated, kernel[::-1, ::-1], x.shape[1], x.shape[2], 1, offset=(pad_h[0], pad_w[0]))
    return grad_x, grad_kernel


depthwise_conv.defvjp(_depthwise_fwd, _depthwise_bwd)


class DepthwiseConv(nn.Module):
    """[N, H, W, C] -> [N, H / stride, W / stride, C], "SAME" padding, no bias: each channel convolved with its
    own k x k filter. Parameters as `nn.Conv(C, (k, k), feature_group_count=C, use_bias=False)` (kernel
    [k, k, 1, C], same initializer), computed by `depthwise_conv` (see the module docstring)."""

    kernel_size: int
    stride: int = 1
    kernel_init: nn.initializers.Initializer = nn.initializers.lecun_normal()

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        k, c = self.kernel_size, x.shape[-1]
        kernel = self.param("kernel", self.kernel_init, (k, k, 1, c), jnp.float32)
        return depthwise_conv(x, kernel[:, :, 0].astype(x.dtype), self.stride)


class PointwiseConv(nn.Module):
    """[..., C_in] -> [..., features]: a 1 x 1 convolution as a matmul over the channels, with the parameters of
    `nn.Conv(features, (1, 1), use_bias=use_bias)` (kernel [1, 1, C_in, features], same initializers)."""

    features: int
    use_bias: bool = True

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        kernel = self.param("kernel", nn.initializers.lecun_normal(), (1, 1, x.shape[-1], self.features), jnp.float32)
        y = x @ kernel[0, 0].astype(x.dtype)
        if self.use_bias:
            y = y + self.param("bias", nn.initializers.zeros_init(), (self.features,), jnp.float32).astype(x.dtype)
        return y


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
            h = PointwiseConv(c_in * self.expand, use_bias=False, name="expand")(h)
            h = nn.swish(_norm(self.groups, h.shape[-1])(h))
        c_mid = h.shape[-1]
        h = DepthwiseConv(self.kernel, self.stride, name="depthwise")(h)
        h = nn.swish(_norm(self.groups, c_mid)(h))
        squeeze = h.mean(axis=(1, 2), keepdims=True)
        squeeze = nn.swish(PointwiseConv(max(1, int(c_in * self.se_ratio)), name="se_reduce")(squeeze))
        h = h * nn.sigmoid(PointwiseConv(c_mid, name="se_expand")(squeeze))
        h = PointwiseConv(self.out_channels, use_bias=False, name="project")(h)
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
        x = PointwiseConv(cfg.channels(cfg.head_channels), use_bias=False, name="head")(x)
        x = nn.swish(_norm(cfg.groups, x.shape[-1])(x))
        return jnp.mean(x, axis=(1, 2))
