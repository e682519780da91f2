"""Small pieces shared by the SigLIP and Gemma modules: dtypes, the remat policy table, the MLPs' gelu."""

from __future__ import annotations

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
