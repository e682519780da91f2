"""SigLIP vision encoder (big_vision ViT parameter layout) with the PaliGemma projector as `head`.

Parameter tree (depth axis L stacked by `nn.scan`; W width, M mlp dim, N heads, H = W / N head dim,
P patch size, E text width)::

    embedding/{kernel [P, P, 3, W], bias [W]}
    pos_embedding                                              [1, num_patches, W]
    Transformer/encoderblock/LayerNorm_{0,1}/{scale, bias}     [L, W]
    Transformer/encoderblock/MultiHeadDotProductAttention_0/{query,key,value}/kernel [L, W, N, H], bias [L, N, H]
    Transformer/encoderblock/MultiHeadDotProductAttention_0/out/kernel [L, N, H, W], bias [L, W]
    Transformer/encoderblock/MlpBlock_0/Dense_0/{kernel [L, W, M], bias [L, M]}
    Transformer/encoderblock/MlpBlock_0/Dense_1/{kernel [L, M, W], bias [L, W]}
    Transformer/encoder_norm/{scale, bias}                     [W]
    head/{kernel [W, E], bias [E]}
"""

from __future__ import annotations

import dataclasses
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from cast_jax.models.common import REMAT_POLICIES, dot_2d, gelu_tanh

LAYER_NORM_EPS = 1e-6


@dataclasses.dataclass(frozen=True)
class SigLIPConfig:
    image_size: int = 224
    patch_size: int = 14
    width: int = 1152
    depth: int = 27
    mlp_dim: int = 4304
    num_heads: int = 16

    def __post_init__(self):
        if self.image_size % self.patch_size:
            raise ValueError(f"image_size {self.image_size} is not a multiple of patch_size {self.patch_size}")
        if self.width % self.num_heads:
            raise ValueError(f"width {self.width} is not divisible by num_heads {self.num_heads}")

    @property
    def num_patches(self) -> int:
        return (self.image_size // self.patch_size) ** 2

    @property
    def head_dim(self) -> int:
        return self.width // self.num_heads


class MultiHeadDotProductAttention(nn.Module):
    num_heads: int
    dtype: Any = jnp.float32
    param_dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        """Full (unmasked) self-attention over [B, T, W], logits and softmax in float32."""
        width = x.shape[-1]
        head_dim = width // self.num_heads
        dense = lambda name: nn.DenseGeneral(
            (self.num_heads, head_dim), dtype=self.dtype, param_dtype=self.param_dtype, dot_general=dot_2d, name=name
        )
        q, k, v = dense("query")(x), dense("key")(x), dense("value")(x)
        q = q * jnp.asarray(head_dim**-0.5, self.dtype)
        logits = jnp.einsum("btnh,bsnh->bnts", q, k, preferred_element_type=jnp.float32)
        probs = jax.nn.softmax(logits, axis=-1).astype(self.dtype)
        out = jnp.einsum("bnts,bsnh->btnh", probs, v)
        return nn.DenseGeneral(width, axis=(-2, -1), dtype=self.dtype, param_dtype=self.param_dtype,
                               dot_general=dot_2d, name="out")(out)


class MlpBlock(nn.Module):
    mlp_dim: int
    dtype: Any = jnp.float32
    param_dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        kw = {"dtype": self.dtype, "param_dtype": self.param_dtype, "kernel_init": nn.initializers.xavier_uniform(),
              "bias_init": nn.initializers.normal(1e-6), "dot_general": dot_2d}
        h = gelu_tanh(nn.Dense(self.mlp_dim, **kw)(x))
        return nn.Dense(x.shape[-1], **kw)(h)


class EncoderBlock(nn.Module):
    config: SigLIPConfig
    dtype: Any = jnp.float32
    param_dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array, _: None) -> tuple[jax.Array, None]:
        kw = {"dtype": self.dtype, "param_dtype": self.param_dtype}
        ln = lambda: nn.LayerNorm(LAYER_NORM_EPS, dtype=self.dtype, param_dtype=self.param_dtype)
        x = x + MultiHeadDotProductAttention(self.config.num_heads, **kw)(ln()(x))
        x = x + MlpBlock(self.config.mlp_dim, **kw)(ln()(x))
        return x, None


class Transformer(nn.Module):
    config: SigLIPConfig
    dtype: Any = jnp.float32
    param_dtype: Any = jnp.float32
    remat_policy: str = "none"

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        block = EncoderBlock
        if self.remat_policy != "none":
            block = nn.remat(EncoderBlock, prevent_cse=False, policy=REMAT_POLICIES[self.remat_policy])
        x, _ = nn.scan(
            block, variable_axes={"params": 0}, split_rngs={"params": True}, in_axes=nn.broadcast,
            length=self.config.depth,
        )(self.config, self.dtype, self.param_dtype, name="encoderblock")(x, None)
        return nn.LayerNorm(LAYER_NORM_EPS, dtype=self.dtype, param_dtype=self.param_dtype, name="encoder_norm")(x)


class SigLIP(nn.Module):
    """Image [B, S, S, 3] in [-1, 1] -> projected tokens [B, num_patches, out_width] (no pooling)."""

    config: SigLIPConfig
    out_width: int
    dtype: Any = jnp.float32
    param_dtype: Any = jnp.float32
    remat_policy: str = "none"

    @nn.compact
    def __call__(self, image: jax.Array) -> jax.Array:
        c = self.config
        if image.shape[1:] != (c.image_size, c.image_size, 3):
            raise ValueError(f"expected images [B, {c.image_size}, {c.image_size}, 3], got {image.shape}")
        p = c.patch_size
        x = nn.Conv(c.width, (p, p), strides=(p, p), padding="VALID", dtype=self.dtype,
                    param_dtype=self.param_dtype, name="embedding")(image.astype(self.dtype))
        x = x.reshape(x.shape[0], -1, c.width)
        pos = self.param("pos_embedding", nn.initializers.normal(c.width**-0.5), (1, c.num_patches, c.width),
                         self.param_dtype)
        x = x + pos.astype(self.dtype)
        x = Transformer(c, self.dtype, self.param_dtype, self.remat_policy, name="Transformer")(x)
        return nn.Dense(self.out_width, dtype=self.dtype, param_dtype=self.param_dtype, dot_general=dot_2d,
                        name="head")(x)
