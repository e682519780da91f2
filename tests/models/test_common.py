import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
from hypothesis import example, given, settings
from hypothesis import strategies as st

from cast_jax.models.common import dot_2d, gelu_tanh

_ref = lambda x: nn.gelu(x, approximate=True)


_C = np.sqrt(2.0 / np.pi)


def _slope64(x) -> np.ndarray:
    """The approximate gelu's exact derivative, in float64."""
    x = np.asarray(x, np.float64)
    t = np.tanh(_C * (x + 0.044715 * x**3))
    return 0.5 * (1.0 + t) + 0.5 * x * (1.0 - t * t) * _C * (1.0 + 3 * 0.044715 * x * x)


def _tanh_rounding_bound(x) -> np.ndarray:
    """How far a float32 evaluation of the derivative may land from `_slope64` when its tanh is off by 4e-7
    (XLA's float32 tanh stops 1.8e-7 short of -1 under the tests' compile flags): the derivative's sensitivity to
    tanh, 0.5 + |x| c (1 + 3 a x^2), times that. It grows as |x|^3: 1.7e-5 at x = -7."""
    x = np.abs(np.asarray(x, np.float64))
    return (0.5 + x * _C * (1.0 + 3 * 0.044715 * x * x)) * 4e-7


@settings(deadline=None, max_examples=30)
@given(st.lists(st.floats(-12.0, 12.0, width=32), min_size=1, max_size=64))
@example([0.0, -7.0])  # found by Hypothesis: autodiff of the formula and the hand-written derivative 2.2e-6 apart
@example([0.0, -6.5])
@example([-6.0, -5.5, -5.0, 3.0])
def test_gelu_tanh_is_the_approximate_gelu_and_its_derivative(xs):
    x = jnp.asarray(xs, jnp.float32)
    np.testing.assert_array_equal(gelu_tanh(x), _ref(x))
    weights = jnp.linspace(-1.0, 2.0, x.size)
    grad = np.asarray(jax.grad(lambda x: jnp.sum(weights * gelu_tanh(x)))(x), np.float64)
    # Against the float64 derivative, within float32 rounding (2e-6 relative) and, in the tail, what tanh's
    # rounding becomes there. Both float32 formulas (this one and autodiff's) are off by up to 1.5e-5 at x = -7,
    # each differently, so comparing them with each other, as this test did, failed on noise.
    w = np.abs(np.asarray(weights, np.float64))
    truth = np.asarray(weights, np.float64) * _slope64(xs)
    np.testing.assert_array_less(np.abs(grad - truth), 2e-6 * (1.0 + np.abs(truth)) + w * _tanh_rounding_bound(xs))


def test_gelu_tanh_gradient_keeps_the_input_dtype_and_works_under_jit_and_remat():
    x = jnp.linspace(-4, 4, 33, dtype=jnp.bfloat16)
    g = jax.jit(jax.grad(lambda x: jnp.sum(jax.checkpoint(gelu_tanh)(x).astype(jnp.float32))))(x)
    assert g.dtype == jnp.bfloat16
    ref = jax.grad(lambda x: jnp.sum(_ref(x.astype(jnp.float32))))(x.astype(jnp.float32))
    np.testing.assert_allclose(g.astype(jnp.float32), ref, rtol=1e-2, atol=1e-2)


@settings(max_examples=40, deadline=None)
@given(lead=st.lists(st.integers(1, 4), min_size=0, max_size=3), contract=st.lists(st.integers(1, 4), min_size=1,
       max_size=2), rest=st.lists(st.integers(1, 4), min_size=0, max_size=2), seed=st.integers(0, 2**16))
def test_dot_2d_is_dot_general_over_trailing_and_leading_axes(lead, contract, rest, seed):
    """Each dense layer's product: lhs [*lead, *contract] with rhs [*contract, *rest], as one 2-D matmul."""
    rng = np.random.default_rng(seed)
    lhs = rng.normal(size=(*lead, *contract)).astype(np.float32)
    rhs = rng.normal(size=(*contract, *rest)).astype(np.float32)
    n = len(contract)
    dims = ((tuple(range(len(lead), len(lead) + n)), tuple(range(n))), ((), ()))
    out = dot_2d(jnp.asarray(lhs), jnp.asarray(rhs), dims)
    assert out.shape == (*lead, *rest)
    np.testing.assert_allclose(out, np.tensordot(lhs, rhs, axes=n), rtol=1e-5, atol=1e-5)


def test_dot_2d_passes_other_products_to_dot_general():
    rng = np.random.default_rng(0)
    a, b = rng.normal(size=(3, 4, 5)).astype(np.float32), rng.normal(size=(3, 5, 2)).astype(np.float32)
    batched = (((2,), (1,)), ((0,), (0,)))  # a batch axis
    np.testing.assert_allclose(dot_2d(a, b, batched), jax.lax.dot_general(a, b, batched), rtol=1e-6)
    c = rng.normal(size=(4, 6)).astype(np.float32)
    leading = (((1,), (0,)), ((), ()))  # lhs contracted on a leading axis
    np.testing.assert_allclose(dot_2d(a, c, leading), jax.lax.dot_general(a, c, leading), rtol=1e-6)
