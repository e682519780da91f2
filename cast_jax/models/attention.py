"""The attention mask, token positions, rotary embeddings and the attention kernel.

One mask function serves training (prefix-LM over a padded batch), prefill and cached decoding.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

# Finite, so that a fully masked (padding) query row softmaxes to uniform instead of NaN.
MASK_VALUE = -2.3819763e38


def make_attention_mask(input_mask: jax.Array, mask_ar: jax.Array) -> jax.Array:
    """Prefix-LM attention: token q sees token k iff both are real and cumsum(mask_ar)[k] <= cumsum(mask_ar)[q].

    Args:
      input_mask: bool [B, L], True on real tokens.
      mask_ar: bool/int [B, L], 0 on the bidirectional prefix (image + prompt), 1 on causal (suffix) tokens.

    Returns:
      bool [B, L, L], indexed [batch, query, key].
    """
    cumsum = jnp.cumsum(mask_ar.astype(jnp.int32), axis=1)
    visible = cumsum[:, None, :] <= cumsum[:, :, None]
    real = input_mask[:, None, :] & input_mask[:, :, None]
    return visible & real


def positions_from_mask(input_mask: jax.Array) -> jax.Array:
    """int32 [B, L] positions that skip padding anywhere in the sequence: cumsum(input_mask) - 1."""
    return jnp.cumsum(input_mask.astype(jnp.int32), axis=1) - 1


def apply_rope(x: jax.Array, positions: jax.Array, base: float) -> jax.Array:
    """Rotary embedding in split-halves form (Gemma's).

    Args:
      x: [B, T, N, H] queries or keys.
      positions: int [B, T].
      base: RoPE wavelength base (10000 for Gemma).
    """
    half = x.shape[-1] // 2
    inv_freq = base ** (-jnp.arange(half, dtype=jnp.float32) * 2.0 / x.shape[-1])
    angles = positions.astype(jnp.float32)[..., None, None] * inv_freq  # [B, T, 1, half]
    sin, cos = jnp.sin(angles), jnp.cos(angles)
    x1, x2 = jnp.split(x.astype(jnp.float32), 2, axis=-1)
    return jnp.concatenate([x1 * cos - x2 * sin, x2 * cos + x1 * sin], axis=-1).astype(x.dtype)


def dot_product_attention(q: jax.Array, k: jax.Array, v: jax.Array, mask: jax.Array) -> jax.Array:
    """Grouped-query attention with float32 logits and softmax.

    Args:
      q: [B, T, N, H], already scaled.
      k, v: [B, S, K, H] with N a multiple of K (K = 1: multi-query; K = N: multi-head).
      mask: bool [B, T, S].

    Returns:
      [B, T, N, H] in q's dtype.
    """
    b, t, n, h = q.shape
    kv_heads = k.shape[2]
    q = q.reshape(b, t, kv_heads, n // kv_heads, h)
    logits = jnp.einsum("btkgh,bskh->bkgts", q, k, preferred_element_type=jnp.float32)
    logits = jnp.where(mask[:, None, None, :, :], logits, MASK_VALUE)
    probs = jax.nn.softmax(logits, axis=-1).astype(v.dtype)
    out = jnp.einsum("bkgts,bskh->btkgh", probs, v)
    return out.reshape(b, t, n, h)
