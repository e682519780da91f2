"""Gemma decoder (big_vision parameter layout), with layers under `nn.scan` and an explicit KV cache.

Parameter tree (scanned layers stacked on a leading depth axis L; N query heads, K kv heads, H head dim,
D width, F mlp dim, V vocabulary rows)::

    embedder/input_embedding                 [V, D]
    layers/pre_attention_norm/scale          [L, D]
    layers/attn/q_einsum/w                   [L, N, D, H]      (K < N)
    layers/attn/kv_einsum/w                  [L, 2, K, D, H]   (K < N)
    layers/attn/qkv_einsum/w                 [L, 3, N, D, H]   (K == N)
    layers/attn/attn_vec_einsum/w            [L, N, H, D]
    layers/pre_ffw_norm/scale                [L, D]
    layers/mlp/gating_einsum                 [L, 2, D, F]      (slot 0 gate, slot 1 up)
    layers/mlp/linear                        [L, F, D]
    final_norm/scale                         [D]
"""

from __future__ import annotations

import dataclasses
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from cast_jax.models import attention
from cast_jax.models.common import REMAT_POLICIES, dense, gelu_tanh

KVCache = tuple[jax.Array, jax.Array]  # (k, v), each [L, B, S, K, H]


@dataclasses.dataclass(frozen=True)
class GemmaConfig:
    width: int = 2048
    depth: int = 18
    mlp_dim: int = 16_384
    num_heads: int = 8
    num_kv_heads: int = 1
    head_dim: int = 256
    rope_base: float = 10_000.0
    norm_eps: float = 1e-6

    def __post_init__(self):
        if not 1 <= self.num_kv_heads <= self.num_heads or self.num_heads % self.num_kv_heads:
            raise ValueError(
                f"num_kv_heads={self.num_kv_heads} must divide num_heads={self.num_heads} (1 <= K <= N)"
            )
        if self.head_dim % 2:
            raise ValueError(f"head_dim must be even for rotary embeddings, got {self.head_dim}")


def _init(in_axis, out_axis, batch_axis=()):
    return nn.initializers.variance_scaling(1.0, "fan_in", "truncated_normal", in_axis, out_axis, batch_axis)


class RMSNorm(nn.Module):
    eps: float = 1e-6
    param_dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        scale = self.param("scale", nn.initializers.zeros_init(), (x.shape[-1],), self.param_dtype)
        x32 = x.astype(jnp.float32)
        normed = x32 * jax.lax.rsqrt(jnp.mean(jnp.square(x32), axis=-1, keepdims=True) + self.eps)
        return (normed * (1.0 + scale.astype(jnp.float32))).astype(x.dtype)


class Einsum(nn.Module):
    """A weight `w` of a fixed shape (big_vision's naming: its checkpoints apply it with an einsum)."""

    shape: tuple[int, ...]
    init: Any
    dtype: Any = jnp.float32
    param_dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array, axes: tuple[int, ...]) -> jax.Array:
        """x [..., *K] times `w` contracted on its `axes` (sizes K): [..., *the other axes of `w`, in order].

        One 2-D matmul (`dense`), on `w` moved so that `axes` lead (a copy of the weight where they do not)."""
        w = self.param("w", self.init, self.shape, self.param_dtype).astype(self.dtype)
        return dense(x, jnp.moveaxis(w, axes, tuple(range(len(axes)))), len(axes))


class Attention(nn.Module):
    config: GemmaConfig
    dtype: Any = jnp.float32
    param_dtype: Any = jnp.float32

    @nn.compact
    def __call__(
        self,
        x: jax.Array,
        positions: jax.Array,
        mask: jax.Array,
        cache: KVCache | None,
        cache_index: jax.Array | int,
        rows: jax.Array | None = None,
    ) -> tuple[jax.Array, KVCache | None]:
        """x [B, T, D], positions [B, T], mask [B, T, S]; cache (k, v) [B, S, K, H] written at cache_index.

        With `rows` int [B, R], only those positions query (the output is [B, R, D]); all T give keys and values.
        """
        c = self.config
        kw = {"dtype": self.dtype, "param_dtype": self.param_dtype}
        q_positions = positions
        if rows is not None:
            mask = jnp.take_along_axis(mask, rows[..., None], axis=1)
            q_positions = jnp.take_along_axis(positions, rows, axis=1)
        if c.num_kv_heads == c.num_heads:
            qkv = Einsum((3, c.num_heads, c.width, c.head_dim), _init(2, 3, (0,)), name="qkv_einsum", **kw)
            qkv = qkv(x, (2,))  # [B, T, 3, N, H]: one weight for all three, queries at every row, then chosen
            q, k, v = qkv[:, :, 0], qkv[:, :, 1], qkv[:, :, 2]
            if rows is not None:
                q = jnp.take_along_axis(q, rows[..., None, None], axis=1)
        else:
            xq = x if rows is None else jnp.take_along_axis(x, rows[..., None], axis=1)
            q = Einsum((c.num_heads, c.width, c.head_dim), _init(1, 2), name="q_einsum", **kw)(xq, (1,))
            kv = Einsum((2, c.num_kv_heads, c.width, c.head_dim), _init(2, 3, (0,)), name="kv_einsum", **kw)
            kv = kv(x, (2,))  # [B, S, 2, K, H]
            k, v = kv[:, :, 0], kv[:, :, 1]
        q = attention.apply_rope(q, q_positions, c.rope_base) * jnp.asarray(c.head_dim**-0.5, self.dtype)
        k = attention.apply_rope(k, positions, c.rope_base)
        if cache is not None:
            k = jax.lax.dynamic_update_slice_in_dim(cache[0], k.astype(cache[0].dtype), cache_index, axis=1)
            v = jax.lax.dynamic_update_slice_in_dim(cache[1], v.astype(cache[1].dtype), cache_index, axis=1)
            cache = (k, v)
        out = attention.dot_product_attention(q, k.astype(self.dtype), v.astype(self.dtype), mask)
        out = Einsum((c.num_heads, c.head_dim, c.width), _init((0, 1), 2), name="attn_vec_einsum", **kw)(out, (0, 1))
        return out, cache


class FeedForward(nn.Module):
    """GeGLU MLP with tanh-approximate gelu; `gating_einsum` slot 0 is the gate, slot 1 the up-projection."""

    width: int
    mlp_dim: int
    dtype: Any = jnp.float32
    param_dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        gating = self.param("gating_einsum", _init(1, 2, (0,)), (2, self.width, self.mlp_dim), self.param_dtype)
        linear = self.param("linear", _init(0, 1), (self.mlp_dim, self.width), self.param_dtype)
        # Two products, not one over "CDF": with the slot axis ahead of D, XLA's CPU dot needs the [2, D, F]
        # weight transposed and copies it on every call (most of a one-token decoding step's time).
        gating = gating.astype(self.dtype)
        hidden = gelu_tanh(dense(x, gating[0])) * dense(x, gating[1])
        return dense(hidden, linear.astype(self.dtype))


class Block(nn.Module):
    """Pre-norm decoder layer; the scan carry is the residual stream, the scanned input its KV cache."""

    config: GemmaConfig
    dtype: Any = jnp.float32
    param_dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x, cache, positions, mask, cache_index, rows=None):
        """x [B, T, D] -> [B, T, D], or [B, R, D] for `rows` int [B, R] (see `Attention`)."""
        c = self.config
        kw = {"dtype": self.dtype, "param_dtype": self.param_dtype}
        h = RMSNorm(c.norm_eps, self.param_dtype, name="pre_attention_norm")(x)
        h, cache = Attention(c, name="attn", **kw)(h, positions, mask, cache, cache_index, rows)
        if rows is not None:
            x = jnp.take_along_axis(x, rows[..., None], axis=1)
        x = x + h
        h = RMSNorm(c.norm_eps, self.param_dtype, name="pre_ffw_norm")(x)
        x = x + FeedForward(c.width, c.mlp_dim, name="mlp", **kw)(h)
        return x, cache


class Embedder(nn.Module):
    vocab_size: int
    width: int
    dtype: Any = jnp.float32
    param_dtype: Any = jnp.float32

    def setup(self):
        self.input_embedding = self.param(
            "input_embedding", _init(1, 0), (self.vocab_size, self.width), self.param_dtype
        )

    def encode(self, tokens: jax.Array) -> jax.Array:
        """int [B, T] -> [B, T, D], scaled by sqrt(D) as Gemma does."""
        x = jnp.take(self.input_embedding, tokens, axis=0).astype(self.dtype)
        return x * jnp.sqrt(jnp.asarray(self.width, jnp.float32)).astype(self.dtype)

    def decode(self, x: jax.Array, token_ids: jax.Array | None = None) -> jax.Array:
        """[..., D] -> [..., V] float32 logits through the tied embedding, or [..., K] for `token_ids` int [K]
        (only those rows are projected: decoding that may emit K of V tokens need not read the other rows)."""
        table = self.input_embedding if token_ids is None else jnp.take(self.input_embedding, token_ids, axis=0)
        return jnp.einsum("...D,VD->...V", x, table.astype(self.dtype), preferred_element_type=jnp.float32)


class Gemma(nn.Module):
    """The decoder: `embed` tokens, run `__call__` over embeddings, `logits` of chosen hidden states."""

    config: GemmaConfig
    vocab_size: int
    dtype: Any = jnp.float32
    param_dtype: Any = jnp.float32
    remat_policy: str = "none"

    def setup(self):
        c = self.config
        kw = {"dtype": self.dtype, "param_dtype": self.param_dtype}
        self.embedder = Embedder(self.vocab_size, c.width, **kw)
        block = Block
        if self.remat_policy != "none":
            block = nn.remat(Block, prevent_cse=False, policy=REMAT_POLICIES[self.remat_policy])
        self.layers = nn.scan(
            block,
            variable_axes={"params": 0},
            split_rngs={"params": True},
            in_axes=(0, nn.broadcast, nn.broadcast, nn.broadcast),
            length=c.depth,
        )(c, **kw)
        self.final_norm = RMSNorm(c.norm_eps, self.param_dtype)

    def embed(self, tokens: jax.Array) -> jax.Array:
        return self.embedder.encode(tokens)

    def __call__(
        self,
        x: jax.Array,
        positions: jax.Array,
        mask: jax.Array,
        cache: KVCache | None = None,
        cache_index: jax.Array | int = 0,
    ) -> tuple[jax.Array, KVCache | None]:
        """Runs all layers.

        Args:
          x: [B, T, D] input embeddings (text, or image + text).
          positions: int [B, T].
          mask: bool [B, T, S]: S = T without a cache, S = cache length with one.
          cache: optional (k, v), each [L, B, S, K, H]; the new keys/values are written at `cache_index`.

        Returns:
          final-normed hidden states [B, T, D] and the updated cache (None without one).
        """
        x, cache = self.layers(x.astype(self.dtype), cache, positions, mask, cache_index)
        return self.final_norm(x), cache

    def prefill(
        self, x: jax.Array, positions: jax.Array, mask: jax.Array, cache: KVCache, rows: jax.Array
    ) -> tuple[jax.Array, KVCache]:
        """`__call__` into a fresh cache when only the hidden states at `rows` int [B, R] are wanted (a prompt's
        last real token): the last layer computes every position's keys and values, but its attention output and
        MLP at those rows only (1 of the `bench` prompt's 280 positions: a seventh of its prefill FLOPs).

        Returns:
          final-normed hidden states [B, R, D] and the cache (k, v), each [L, B, S, K, H].
        """
        # The scanned stack's parameters [L, ...]: the first L - 1 layers in a scan, then the last on its rows;
        # per layer the same arithmetic as `self.layers`.
        stacked = self.variables["params"]["layers"]
        block = Block(self.config, dtype=self.dtype, param_dtype=self.param_dtype, parent=None)

        def layer(x, xs):
            params, k, v = xs
            x, (k, v) = block.apply({"params": params}, x, (k, v), positions, mask, 0)
            return x, (k, v)

        x, (k, v) = jax.lax.scan(layer, x.astype(self.dtype), jax.tree.map(lambda a: a[:-1], (stacked, *cache)))
        params, k_last, v_last = jax.tree.map(lambda a: a[-1], (stacked, *cache))
        x, (k_last, v_last) = block.apply({"params": params}, x, (k_last, v_last), positions, mask, 0, rows)
        return self.final_norm(x), (jnp.concatenate([k, k_last[None]]), jnp.concatenate([v, v_last[None]]))

    def logits(self, hidden: jax.Array, token_ids: jax.Array | None = None) -> jax.Array:
        return self.embedder.decode(hidden, token_ids)

