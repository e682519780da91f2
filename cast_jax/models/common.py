"""Small pieces shared by the SigLIP and Gemma modules: dtypes, the remat policy table, the dense layers' matmul,
the MLPs' gelu."""

from __future__ import annotations

import math
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

DTYPES: dict[str, Any] = {"float32": jnp.float32, "bfloat16": jnp.bfloat16, "float16": jnp.float16}

# Remat policies for the scanned layers; "none" disables rematerialization altogether.
REMAT_POLICIES: dict[str, Any] = {
    "none": None,
    "nothing_saveable": jax.checkpoint_policies.nothing_saveable,
    "dots_saveable": jax.checkpoint_policies.dots_saveable,
    "dots_with_no_batch_dims_saveable": jax.checkpoint_policies.dots_with_no_batch_dims_saveable,
    "everything_saveable": jax.checkpoint_policies.everything_saveable,
}


def dtype_of(name: str) -> Any:
    if name not in DTYPES:
        raise ValueError(f"unknown dtype {name!r}; expected one of {sorted(DTYPES)}")
    return DTYPES[name]


def dot_2d(lhs: jax.Array, rhs: jax.Array, dimension_numbers: Any, precision: Any = None,
           preferred_element_type: Any = None) -> jax.Array:
    """`jax.lax.dot_general` (a Flax `dot_general`), computed as one 2-D matmul when `lhs` [..., *K] is contracted
    on its trailing axes with the leading axes of `rhs` [*K, *N], in order and without batch axes (every dense
    layer): -> [..., *N]; any other product is passed on unchanged.

    XLA's CPU backend runs the N-D form of the same product far slower, and in its backward pass writes
    activations transposed (a GeGLU MLP of the `bench` text tower, fwd + bwd: 353 ms as 2-D matmuls, 488 ms as
    3-D einsums). The reshapes are free: both operands are contiguous.
    """
    (lhs_contract, rhs_contract), (lhs_batch, rhs_batch) = dimension_numbers
    n = len(lhs_contract)
    trailing = tuple(range(lhs.ndim - n, lhs.ndim))
    if lhs_batch or rhs_batch or tuple(lhs_contract) != trailing or tuple(rhs_contract) != tuple(range(n)):
        return jax.lax.dot_general(lhs, rhs, dimension_numbers, precision=precision,
                                   preferred_element_type=preferred_element_type)
    k = math.prod(rhs.shape[:n])
    out = jax.lax.dot_general(lhs.reshape(-1, k), rhs.reshape(k, -1), (((1,), (0,)), ((), ())),
                              precision=precision, preferred_element_type=preferred_element_type)
    return out.reshape(*lhs.shape[:lhs.ndim - n], *rhs.shape[n:])


def dense(x: jax.Array, w: jax.Array, n: int = 1) -> jax.Array:
    """x [..., *K] times w [*K, *N], K being w's first `n` axes: [..., *N], as one 2-D matmul (`dot_2d`)."""
    return dot_2d(x, w, ((tuple(range(x.ndim - n, x.ndim)), tuple(range(n))), ((), ())))


def check_remat_policy(name: str) -> None:
    if name not in REMAT_POLICIES:
        raise ValueError(f"unknown remat_policy {name!r}; expected one of {sorted(REMAT_POLICIES)}")


_SQRT_2_OVER_PI = float(np.sqrt(2.0 / np.pi))


@jax.custom_vjp
def gelu_tanh(x: jax.Array) -> jax.Array:
    """The tanh-approximate gelu (as `nn.gelu(x, approximate=True)`), with a hand-written derivative.

    Autodiff of the formula keeps six activation-sized intermediates per layer for the backward pass, and XLA's
    CPU backend fuses their product into a transposed, strided write (a third of a training step's MLP time);
    this keeps only `x` and recomputes the derivative from it.
    """
    return nn.gelu(x, approximate=True)


def _gelu_tanh_fwd(x: jax.Array) -> tuple[jax.Array, jax.Array]:
    return gelu_tanh(x), x


def _gelu_tanh_bwd(x: jax.Array, g: jax.Array) -> tuple[jax.Array]:
    x32 = x.astype(jnp.float32)
    t = jnp.tanh(_SQRT_2_OVER_PI * (x32 + 0.044715 * x32**3))
    slope = 0.5 * (1.0 + t) + 0.5 * x32 * (1.0 - t * t) * _SQRT_2_OVER_PI * (1.0 + 3 * 0.044715 * x32 * x32)
    return ((g.astype(jnp.float32) * slope).astype(g.dtype),)


gelu_tanh.defvjp(_gelu_tanh_fwd, _gelu_tanh_bwd)
