"""The jitted train and eval steps, generic over the task's pure loss and evaluate functions."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import optax
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from cast_jax.tasks.base import Batch, Metrics, SumCount
from cast_jax.train import mesh as mesh_lib
from cast_jax.train.state import TrainState

LossFn = Callable[[Any, Batch, jax.Array], tuple[jax.Array, Metrics]]


def _micro_batches(batch: Batch, accum_steps: int, mesh: Mesh) -> Batch:
    """[B, ...] -> [accum_steps, B / accum_steps, ...], micro-batch i = rows i, i + k, i + 2k, ...

    Strided rather than contiguous so that every device holds its share of every micro-batch (the global
    batch is laid out in contiguous per-device blocks).
    """
    spec = NamedSharding(mesh, PartitionSpec(None, mesh_lib.BATCH_AXES))

    def split(x):
        x = x.reshape(x.shape[0] // accum_steps, accum_steps, *x.shape[1:]).swapaxes(0, 1)
        return jax.lax.with_sharding_constraint(x, spec)

    return jax.tree.map(split, batch)


def make_train_step(
    loss_fn: LossFn,
    tx: optax.GradientTransformation,
    schedule: optax.Schedule,
    frozen: Any,
    base_rng: jax.Array,
    mesh: Mesh,
    accum_steps: int = 1,
    ema_decay: float = 0.0,
) -> Callable[[TrainState, Batch], tuple[TrainState, Metrics]]:
    """(state, global batch) -> (new state, scalar metrics); jit it with the state donated.

    Gradients of frozen parameters are never computed (their leaves pass through `stop_gradient`, so the
    backward pass through e.g. a frozen vision tower is pruned). With `accum_steps` > 1 the batch is split
    into micro-batches whose gradients are averaged before one optimizer update.
    """

    def grads_and_metrics(params, batch, rng):
        def objective(p):
            p = jax.tree.map(lambda x, f: jax.lax.stop_gradient(x) if f else x, p, frozen)
            return loss_fn(p, batch, rng)

        (loss, metrics), grads = jax.value_and_grad(objective, has_aux=True)(params)
        return grads, {"loss": loss, **metrics}

    def step(state: TrainState, batch: Batch) -> tuple[TrainState, Metrics]:
        rng = jax.random.fold_in(base_rng, state.step)
        if accum_steps == 1:
            grads, metrics = grads_and_metrics(state.params, batch, rng)
        else:
            def body(acc, xs):
                micro, i = xs
                g, m = grads_and_metrics(state.params, micro, jax.random.fold_in(rng, i))
                return jax.tree.map(jnp.add, acc, (g, m)), None

            zeros = jax.eval_shape(grads_and_metrics, state.params, jax.tree.map(lambda x: x[0], batch), rng)
            zeros = jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), zeros)
            micro = _micro_batches(batch, accum_steps, mesh)
            (grads, metrics), _ = jax.lax.scan(body, zeros, (micro, jnp.arange(accum_steps)))
            grads, metrics = jax.tree.map(lambda x: x / accum_steps, (grads, metrics))
        trained = jax.tree.map(lambda g, f: jnp.zeros((), g.dtype) if f else g, grads, frozen)
        updates, opt_state = tx.update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        ema = state.ema
        if ema is not None:
            ema = jax.tree.map(lambda e, p: ema_decay * e + (1.0 - ema_decay) * p, ema, params)
        metrics["grad_norm"] = optax.tree.norm(trained)
        metrics["param_norm"] = optax.tree.norm(params)
        metrics["lr"] = schedule(state.step)
        return TrainState(step=state.step + 1, params=params, opt_state=opt_state, ema=ema), metrics

    return step


def make_eval_step(loss_fn: LossFn, evaluate_fn: Callable[[Any, Batch, jax.Array], dict[str, SumCount]],
                   base_rng: jax.Array) -> Callable[[Any, Batch, jax.Array], dict[str, SumCount]]:
    """(params, global batch, batch index) -> the task's (sum, count) metrics plus the loss and its metrics
    (weighted by the batch size)."""

    def step(params, batch, index):
        rng = jax.random.fold_in(base_rng, index)
        loss, metrics = loss_fn(params, batch, rng)
        n = jnp.asarray(jax.tree.leaves(batch)[0].shape[0], jnp.float32)
        out = {k: (v * n, n) for k, v in {"loss": loss, **metrics}.items()}
        return {**out, **evaluate_fn(params, batch, jax.random.fold_in(rng, 1))}

    return step
