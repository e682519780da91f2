"""Several observations in one jitted call, each computed exactly as `act` computes it alone.

A vectorized batch (one forward over [B, ...]) is not bit-identical to B calls of batch 1: XLA picks matmul,
convolution and reduction kernels by shape, and their summation orders differ in the last bits (measured on
CPU: ~1e-6 on a diffusion chunk). `per_item` instead runs the batch-1 computation in a loop inside one
jitted program (a `fori_loop` whose body sees [1, ...] slices, with the parameters as an argument, never a
baked-in constant), so every item's result is the one `act` returns, while the batch still costs one
dispatch and one host-device transfer. The batch is padded to a power of two so that at most log2(max batch)
programs are compiled; the loop runs over the real items only, so padding costs no compute.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np


def bucket(n: int) -> int:
    """The padded batch size for n >= 1 items: the next power of two."""
    if n < 1:
        raise ValueError(f"a batch needs at least one item, got {n}")
    return 1 << (n - 1).bit_length()


def pad_leading(tree: Any, size: int) -> Any:
    """Every array leaf [n, ...] -> [size, ...], padded with copies of item 0 (valid inputs for any model)."""
    def pad(x: np.ndarray) -> np.ndarray:
        x = np.asarray(x)
        return x if len(x) == size else np.concatenate([x, np.repeat(x[:1], size - len(x), axis=0)])

    return jax.tree.map(pad, tree)


def per_item(fn: Callable[[Any, Any], jax.Array], out_shape: tuple[int, ...], out_dtype: Any
             ) -> Callable[[Any, Any, jax.Array], jax.Array]:
    """A jitted (params, inputs [P, ...] pytree, n) -> outputs [P, *out_shape] that computes
    fn(params, inputs[i:i+1])[0] for i < n one item at a time; rows >= n are zeros.

    fn: (params, a batch-1 pytree [1, ...]) -> [1, *out_shape], the function `act` jits.
    """
    def run(params: Any, inputs: Any, n: jax.Array) -> jax.Array:
        size = jax.tree.leaves(inputs)[0].shape[0]

        def body(i: jax.Array, out: jax.Array) -> jax.Array:
            item = jax.tree.map(lambda x: jax.lax.dynamic_slice_in_dim(x, i, 1), inputs)
            return jax.lax.dynamic_update_slice_in_dim(out, fn(params, item).astype(out_dtype), i, 0)

        return jax.lax.fori_loop(0, n, body, jnp.zeros((size, *out_shape), out_dtype))

    return jax.jit(run)
