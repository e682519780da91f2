"""Autoregressive decoding for PaliGemma: with a fixed-size KV cache (prefill + steps) or by full recomputation.

Both paths run the whole loop inside `lax.scan` (no Python loop per token), take prompts padded at the end
(cast_jax/tokenizers/prompt.py with suffix=None), and agree token for token; recomputation is the reference
and a benchmark baseline. After an example emits EOS it emits PAD.
"""

from __future__ import annotations

import functools
from typing import Any

import jax
import jax.numpy as jnp

from cast_jax.models.paligemma import PaliGemma
from cast_jax.tokenizers import vocab

RULES: tuple[str, ...] = ("argmax", "median")


def _pick(logits: jax.Array, rng: jax.Array, temperature: float, rule: str = "argmax") -> jax.Array:
    """logits [B, K] -> int32 [B], an index into the K candidates: a sample at `temperature` > 0; at 0, the
    `rule`'s candidate:

    "argmax": the most likely one.
    "median": the one where the cumulative probability, in candidate order, first reaches one half. For ordinal
      tokens (action bins) this is the point estimate with the least expected absolute error; argmax picks the
      narrowest peak instead, e.g. "straight ahead" when most of the mass is spread over the many bins of a turn.
    """
    if temperature > 0.0:
        return jax.random.categorical(rng, logits / temperature, axis=-1).astype(jnp.int32)
    if rule == "median":
        cdf = jnp.cumsum(jax.nn.softmax(logits.astype(jnp.float32), axis=-1), axis=-1)
        return jnp.argmax(cdf >= 0.5, axis=-1).astype(jnp.int32)
    return jnp.argmax(logits, axis=-1).astype(jnp.int32)


@functools.partial(jax.jit, static_argnames=("model", "max_new_tokens", "temperature", "rule", "eos_id", "use_cache"))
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
    token_ids: jax.Array | None = None,
    rule: str = "argmax",
    eos_id: int = vocab.EOS_ID,
    use_cache: bool = True,
) -> jax.Array:
    """Decodes `max_new_tokens` tokens after each prompt.

    Args:
      model: the PaliGemma module (hashable: its config is frozen).
      params: its parameters.
      image: [B, S, S, 3]; tokens, input_mask, mask_ar: [B, T], prompts padded at the end.
      temperature: 0 for deterministic decoding by `rule`, > 0 for sampling.
      rng: key for sampling (required when temperature > 0); step i uses the i-th split of it on either path.
      token_ids: optional int [K], ascending: the only tokens that may be emitted (e.g. the action bins). Only
        their embedding rows are projected, so a step reads K rows of the vocabulary instead of all V.
      rule: "argmax" or "median" (`_pick`); the median needs ordinal `token_ids` (the action bins).
      use_cache: KV cache (prefill + one-token steps) or full recomputation of the sequence at every step.

    Returns:
      int32 [B, max_new_tokens].
    """
    if temperature > 0.0 and rng is None:
        raise ValueError("sampling with temperature > 0 needs an rng key")
    if rule not in RULES:
        raise ValueError(f"unknown decoding rule {rule!r}; expected one of {RULES}")
    keys = jax.random.split(jax.random.key(0) if rng is None else rng, max_new_tokens)
    choose = functools.partial(_pick, temperature=temperature, rule=rule)
    if token_ids is None:
        pick = choose
    else:
        token_ids = jnp.asarray(token_ids, jnp.int32)
        pick = lambda logits, key: token_ids[choose(logits, key)]
    run = _cached if use_cache else _recomputed
    out = run(model, params, image, tokens, input_mask, mask_ar, keys, pick, token_ids)  # [B, max_new_tokens]
    # Everything after an example's first EOS becomes PAD (the loops keep stepping those rows harmlessly).
    after_eos = jnp.cumsum(out == eos_id, axis=1) - (out == eos_id) > 0
    return jnp.where(after_eos, vocab.PAD_ID, out)


def _cached(model, params, image, tokens, input_mask, mask_ar, keys, pick, token_ids) -> jax.Array:
    variables = {"params": params}
    prompt_len = model.config.vision.num_patches + tokens.shape[1]
    logits, cache, cache_mask, position = model.apply(
        variables, image, tokens, input_mask, mask_ar, prompt_len + len(keys), token_ids, method=PaliGemma.prefill
    )
    first = pick(logits, keys[0])

    def step(carry, xs):
        token, cache, cache_mask = carry
        t, key = xs
        logits, cache, cache_mask = model.apply(
            variables, token, cache, cache_mask, position + t, prompt_len + t, token_ids,
            method=PaliGemma.decode_step,
        )
        new = pick(logits, key)
        return (new, cache, cache_mask), new

    _, rest = jax.lax.scan(step, (first, cache, cache_mask), (jnp.arange(len(keys) - 1), keys[1:]))
    return jnp.concatenate([first[:, None], rest.T], axis=1)


def _recomputed(model, params, image, tokens, input_mask, mask_ar, keys, pick, token_ids) -> jax.Array:
    b, t = tokens.shape
    n = len(keys)
    seq = jnp.pad(tokens, ((0, 0), (0, n)))
    seq_input = jnp.pad(input_mask.astype(bool), ((0, 0), (0, n)))
    seq_ar = jnp.pad(mask_ar.astype(bool), ((0, 0), (0, n)), constant_values=True)
    last = jnp.max(jnp.where(input_mask, jnp.arange(t), -1), axis=1)

    def step(carry, xs):
        seq, seq_input = carry
        i, key = xs
        # The last real token so far: the prompt's last one, then each newly appended one (at slot t + i - 1).
        pos = jnp.where(i == 0, last, t + i - 1)
        logits = model.apply({"params": params}, image, seq, seq_input, seq_ar, pos[:, None].astype(jnp.int32),
                             token_ids)
        new = pick(logits[:, 0], key)
        seq = jax.lax.dynamic_update_slice_in_dim(seq, new[:, None], t + i, axis=1)
        seq_input = jax.lax.dynamic_update_slice_in_dim(seq_input, jnp.ones((b, 1), bool), t + i, axis=1)
        return (seq, seq_input), new

    _, out = jax.lax.scan(step, (seq, seq_input), (jnp.arange(n), keys))
    return out.T
