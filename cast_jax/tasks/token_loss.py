"""The VLA's token loss: cross-entropy, with the action bins' targets optionally spread over neighbouring bins.

Action bins are ordinal: a target in bin 40 makes bins 39 and 41 nearly as right, but plain cross-entropy treats
every other bin as equally wrong, so each of the 128 bins must be learned from its own examples. With
`sigma` > 0 an action token's target is instead a Gaussian over the bins centred on the target bin (standard
deviation `sigma` bins, truncated to the bin range and renormalized), the histogram loss of Imani & White (2018)
("HL-Gauss" in Farebrother et al., 2024): neighbouring bins share their examples, and a model that is close is
rewarded for it. Other targets (EOS, text) stay one-hot. sigma = 0 is exactly the integer-label cross-entropy.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def bin_targets(bins: jax.Array, num_bins: int, sigma: float) -> jax.Array:
    """int [...] bin indices -> float32 [..., num_bins]: the Gaussian target distribution over the bins (one-hot
    when sigma = 0)."""
    if sigma <= 0:
        return jax.nn.one_hot(bins, num_bins, dtype=jnp.float32)
    offsets = jnp.arange(num_bins, dtype=jnp.float32) - bins[..., None].astype(jnp.float32)
    weights = jnp.exp(-0.5 * (offsets / sigma) ** 2)
    return weights / weights.sum(axis=-1, keepdims=True)


def token_cross_entropy(logits: jax.Array, targets: jax.Array, first_bin_id: int, num_bins: int,
                        sigma: float = 0.0) -> jax.Array:
    """Per-token cross-entropy [...] of logits [..., V] against integer targets [...]; targets that are action
    bins (ids first_bin_id .. first_bin_id + num_bins - 1) against `bin_targets` instead of their one-hot.

    Only the num_bins action columns of the logits are gathered, never a [..., V] target array (V is 257k for
    PaliGemma)."""
    logits = logits.astype(jnp.float32)
    log_z = jax.nn.logsumexp(logits, axis=-1)
    one_hot = log_z - jnp.take_along_axis(logits, targets[..., None], axis=-1)[..., 0]
    if sigma <= 0:
        return one_hot
    bins = targets - first_bin_id
    is_bin = (bins >= 0) & (bins < num_bins)
    q = bin_targets(jnp.clip(bins, 0, num_bins - 1), num_bins, sigma)
    bin_logits = jax.lax.dynamic_slice_in_dim(logits, first_bin_id, num_bins, axis=-1)
    spread = log_z - (q * bin_logits).sum(axis=-1)
    return jnp.where(is_bin, spread, one_hot)
