"""The train state and its sharded creation (jitted from `jax.eval_shape`, never materialized whole)."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import flax.struct
import jax
import jax.numpy as jnp
import optax
from jax.sharding import Mesh

from cast_jax.train import mesh as mesh_lib


@flax.struct.dataclass
class TrainState:
    """Everything a step changes. `ema` is None when EMA is off.

    Randomness is not state: step i uses ``fold_in(PRNGKey(config.seed), i)``, so a resumed run draws the
    same numbers as an uninterrupted one.
    """

    step: jax.Array  # int32 scalar: optimizer steps taken
    params: Any
    opt_state: Any
    ema: Any


def create(init_params: Callable[[jax.Array], Any], tx: optax.GradientTransformation, rng: jax.Array,
           use_ema: bool) -> TrainState:
    """A fresh state (pure; run it under `jit` with out shardings, see `init_sharded`)."""
    params = init_params(rng)
    return TrainState(step=jnp.zeros((), jnp.int32), params=params, opt_state=tx.init(params),
                      ema=params if use_ema else None)


def abstract_state(init_params: Callable[[jax.Array], Any], tx: optax.GradientTransformation,
                   use_ema: bool) -> TrainState:
    """Shapes and dtypes of the state, without allocating anything."""
    return jax.eval_shape(lambda rng: create(init_params, tx, rng, use_ema), jax.random.PRNGKey(0))


def state_shardings(abstract: TrainState, mesh: Mesh, min_shard_bytes: int) -> TrainState:
    """The sharding rule of mesh.py applied to every array of the state (scalars end up replicated)."""
    return mesh_lib.tree_shardings(abstract, mesh, min_shard_bytes)


def init_sharded(init_params: Callable[[jax.Array], Any], tx: optax.GradientTransformation, rng: jax.Array,
                 use_ema: bool, shardings: TrainState) -> TrainState:
    """Creates the state directly in its sharded layout: each device only ever holds its own shards."""
    return jax.jit(lambda r: create(init_params, tx, r, use_ema), out_shardings=shardings)(rng)


def with_shardings(abstract: TrainState, shardings: TrainState) -> TrainState:
    """ShapeDtypeStructs carrying target shardings (what a checkpoint restore lays the arrays out to)."""
    return jax.tree.map(lambda a, s: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=s), abstract, shardings)
