"""Autoregressive decoding for PaliGemma: with a fixed-size KV cache (prefill + steps) or by full recomputation.

Both run the whole loop inside `lax.scan` (no Python loop per token), take prompts padded at the end
(cast_jax/tokenizers/prompt.py with suffix=None), and agree token for token; the uncached variant exists as a
reference and for benchmarks. After an example emits EOS it emits PAD.
"""

from __future__ import annotations

import functools
from typing import Any

import jax
import jax.numpy as jnp

from cast_jax.models.paligemma import PaliGemma
from cast_jax.tokenizers import vocab


def _pick(logits: jax.Array, rng: jax.Array, temperature: float, logits_mask: jax.Array | None) -> jax.Array:
    """logits [B, V] -> int32 [B]: argmax when temperature == 0, else a sample at that temperature."""
    if logits_mask is not None:
        logits = jnp.where(logits_mask, logits, -jnp.inf)
    if temperature == 0.0:
        return jnp.argmax(logits, axis=-1).astype(jnp.int32)
    return jax.random.categorical(rng, logits / temperature, axis=-1).astype(jnp.int32)


def _finish(token: jax.Array, done: jax.Array, eos_id: int) -> tuple[jax.Array, jax.Array]:
    out = jnp.where(done, vocab.PAD_ID, token)
    return out, done | (token == eos_id)


@functools.partial(jax.jit, static_argnames=("model", "max_new_tokens", "temperature", "eos_id"))
def generate(
    model: PaliGemma,
    params: Any,
    image: jax.Array,
    tokens: jax.Array,
    input_mask: jax.Array,
    mask_ar: jax.Array,
    *,
    max_new_tokens: int,
    temperature: float = 0.0,
    rng: jax.Array | None = None,
    logits_mask: jax.Array | None = None,
    eos_id: int = vocab.EOS_ID,
) -> jax.Array:
    """Decodes `max_new_tokens` tokens after each prompt with a KV cache.

    Args:
      model: the PaliGemma module (hashable: its config is frozen).
      params: its parameters.
      image: [B, S, S, 3]; tokens, input_mask, mask_ar: [B, T], prompts padded at the end.
      temperature: 0 for greedy decoding.
      rng: key for sampling (required when temperature > 0).
      logits_mask: optional bool [V]; False entries are never emitted (e.g. only action tokens + EOS).

    Returns:
      int32 [B, max_new_tokens].
    """
    if temperature > 0.0 and rng is None:
        raise ValueError("sampling with temperature > 0 needs an rng key")
    rng = jax.random.key(0) if rng is None else rng
    variables = {"params": params}
    prompt_len = model.config.vision.num_patches + tokens.shape[1]
    cache_size = prompt_len + max_new_tokens
    logits, cache, cache_mask, position = model.apply(
        variables, image, tokens, input_mask, mask_ar, cache_size, method=PaliGemma.prefill
    )
    keys = jax.random.split(rng, max_new_tokens)
    first, done = _finish(_pick(logits, keys[0], temperature, logits_mask), jnp.zeros(tokens.shape[0], bool), eos_id)

    def step(carry, xs):
        token, cache, cache_mask, done = carry
        t, key = xs
        logits, cache, cache_mask = model.apply(
            variables, token, cache, cache_mask, position + t, prompt_len + t, method=PaliGemma.decode_step
        )
        new, done = _finish(_pick(logits, key, temperature, logits_mask), done, eos_id)
        return (new, cache, cache_mask, done), new

    # Feeding a PAD after EOS is harmless: that row's outputs are masked to PAD anyway.
    _, rest = jax.lax.scan(step, (first, cache, cache_mask, done), (jnp.arange(max_new_tokens - 1), keys[1:]))
    return jnp.concatenate([first[:, None], rest.T], axis=1)


@functools.partial(jax.jit, static_argnames=("model", "max_new_tokens", "temperature", "eos_id"))
def generate_uncached(
    model: PaliGemma,
    params: Any,
    image: jax.Array,
    tokens: jax.Array,
    input_mask: jax.Array,
    mask_ar: jax.Array,
    *,
    max_new_tokens: int,
    temperature: float = 0.0,
    rng: jax.Array | None = None,
    logits_mask: jax.Array | None = None,
    eos_id: int = vocab.EOS_ID,
) -> jax.Array:
    """Same contract as `generate`, recomputing the whole sequence for every new token (reference path)."""
    if temperature > 0.0 and rng is None:
        raise ValueError("sampling with temperature > 0 needs an rng key")
    rng = jax.random.key(0) if rng is None else rng
    b, t = tokens.shape
    seq = jnp.pad(tokens, ((0, 0), (0, max_new_tokens)))
    seq_input = jnp.pad(input_mask.astype(bool), ((0, 0), (0, max_new_tokens)))
    seq_ar = jnp.pad(mask_ar.astype(bool), ((0, 0), (0, max_new_tokens)), constant_values=True)
    last = jnp.max(jnp.where(input_mask, jnp.arange(t), -1), axis=1)
    keys = jax.random.split(rng, max_new_tokens)

    def step(carry, xs):
        seq, seq_input, done = carry
        i, key = xs
        # The last real token so far: the prompt's last one, then each newly appended one (at slot t + i - 1).
        pos = jnp.where(i == 0, last, t + i - 1)
        logits = model.apply({"params": params}, image, seq, seq_input, seq_ar, pos[:, None].astype(jnp.int32))
        new, done = _finish(_pick(logits[:, 0], key, temperature, logits_mask), done, eos_id)
        seq = jax.lax.dynamic_update_slice_in_dim(seq, new[:, None], t + i, axis=1)
        seq_input = jax.lax.dynamic_update_slice_in_dim(seq_input, jnp.ones((b, 1), bool), t + i, axis=1)
        return (seq, seq_input, done), new

    _, out = jax.lax.scan(step, (seq, seq_input, jnp.zeros(b, bool)), (jnp.arange(max_new_tokens), keys))
    return out.T
