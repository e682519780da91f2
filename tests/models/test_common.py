import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from cast_jax.models.common import gelu_tanh

_ref = lambda x: nn.gelu(x, approximate=True)


@settings(deadline=None, max_examples=30)
@given(st.lists(st.floats(-12.0, 12.0, width=32), min_size=1, max_size=64))
def test_gelu_tanh_is_the_approximate_gelu_and_its_derivative(xs):
    x = jnp.asarray(xs, jnp.float32)
    np.testing.assert_array_equal(gelu_tanh(x), _ref(x))
    weights = jnp.linspace(-1.0, 2.0, x.size)
    grad = jax.grad(lambda x: jnp.sum(weights * gelu_tanh(x)))(x)
    np.testing.assert_allclose(grad, jax.grad(lambda x: jnp.sum(weights * _ref(x)))(x), rtol=2e-6, atol=2e-6)


def test_gelu_tanh_gradient_keeps_the_input_dtype_and_works_under_jit_and_remat():
    x = jnp.linspace(-4, 4, 33, dtype=jnp.bfloat16)
    g = jax.jit(jax.grad(lambda x: jnp.sum(jax.checkpoint(gelu_tanh)(x).astype(jnp.float32))))(x)
    assert g.dtype == jnp.bfloat16
    ref = jax.grad(lambda x: jnp.sum(_ref(x.astype(jnp.float32))))(x.astype(jnp.float32))
    np.testing.assert_allclose(g.astype(jnp.float32), ref, rtol=1e-2, atol=1e-2)
