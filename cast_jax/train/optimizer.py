"""AdamW with linear warmup + cosine decay, global-norm clipping, a weight-decay mask and frozen parameters.

Config (``config.optimizer``): lr, warmup_steps, end_lr_fraction (the cosine reaches lr * end_lr_fraction
exactly at config.num_steps), b1, b2, eps, weight_decay, grad_clip (0 = off), grad_accum_steps,
freeze (a regex over "/"-joined parameter paths, "" = train everything), ema_decay (0 = no EMA).

Weight decay applies to arrays with two or more dimensions (kernels, embeddings), never to norms' scales
or biases. Frozen parameters get no update and no optimizer state.
"""

from __future__ import annotations

import re
from typing import Any

import jax
import ml_collections
import optax

from cast_jax.errors import ConfigError


def path_str(path: tuple[Any, ...]) -> str:
    """A pytree key path as "img/embedding/kernel"."""
    return "/".join(str(getattr(k, "key", getattr(k, "name", getattr(k, "idx", k)))) for k in path)


def frozen_mask(params: Any, freeze: str) -> Any:
    """Bool pytree: True where the parameter's path matches the `freeze` regex (searched, not anchored)."""
    if not freeze:
        return jax.tree.map(lambda _: False, params)
    try:
        pattern = re.compile(freeze)
    except re.error as e:
        raise ConfigError(f"optimizer.freeze={freeze!r} is not a valid regex: {e}") from e
    mask = jax.tree_util.tree_map_with_path(lambda p, _: bool(pattern.search(path_str(p))), params)
    if not any(jax.tree.leaves(mask)):
        raise ConfigError(f"optimizer.freeze={freeze!r} matches no parameter (paths look like 'img/head/kernel')")
    if all(jax.tree.leaves(mask)):
        raise ConfigError(f"optimizer.freeze={freeze!r} freezes every parameter")
    return mask


def learning_rate_schedule(opt: ml_collections.ConfigDict, num_steps: int) -> optax.Schedule:
    """0 -> lr linearly over warmup_steps, then cosine down to lr * end_lr_fraction at step `num_steps`."""
    if not 0 <= opt.warmup_steps < num_steps:
        raise ConfigError(f"optimizer.warmup_steps={opt.warmup_steps} must lie in [0, num_steps={num_steps})")
    return optax.warmup_cosine_decay_schedule(
        init_value=0.0,
        peak_value=opt.lr,
        warmup_steps=opt.warmup_steps,
        decay_steps=num_steps,  # optax counts the warmup inside decay_steps: the schedule ends at num_steps
        end_value=opt.lr * opt.end_lr_fraction,
    )


def make_optimizer(opt: ml_collections.ConfigDict, num_steps: int, params: Any) -> optax.GradientTransformation:
    """The full update rule for `params` (a pytree of arrays or ShapeDtypeStructs)."""
    schedule = learning_rate_schedule(opt, num_steps)
    decay_mask = jax.tree.map(lambda x: len(x.shape) >= 2, params)
    chain = [optax.clip_by_global_norm(opt.grad_clip)] if opt.grad_clip > 0 else []
    chain.append(optax.adamw(schedule, b1=opt.b1, b2=opt.b2, eps=opt.eps, weight_decay=opt.weight_decay,
                             mask=decay_mask))
    tx = optax.chain(*chain)
    mask = frozen_mask(params, opt.freeze)
    if any(jax.tree.leaves(mask)):
        labels = jax.tree.map(lambda frozen: "frozen" if frozen else "trained", mask)
        tx = optax.multi_transform({"trained": tx, "frozen": optax.set_to_zero()}, labels)
    return tx
