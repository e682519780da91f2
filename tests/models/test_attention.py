import jax.numpy as jnp
import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from cast_jax.models import attention


@st.composite
def masks(draw):
    length = draw(st.integers(1, 12))
    input_mask = draw(st.lists(st.booleans(), min_size=length, max_size=length))
    mask_ar = draw(st.lists(st.booleans(), min_size=length, max_size=length))
    return np.array([input_mask]), np.array([mask_ar])


@given(masks())
@settings(max_examples=60, deadline=None)
def test_mask_matches_definition(m):
    input_mask, mask_ar = m
    got = np.asarray(attention.make_attention_mask(jnp.asarray(input_mask), jnp.asarray(mask_ar)))[0]
    cum = np.cumsum(mask_ar[0])
    n = len(cum)
    want = np.array([[input_mask[0, q] and input_mask[0, k] and cum[k] <= cum[q] for k in range(n)] for q in range(n)])
    np.testing.assert_array_equal(got, want)


def test_prefix_is_bidirectional_and_suffix_causal():
    input_mask = jnp.array([[1, 1, 1, 1, 1, 0]], bool)
    mask_ar = jnp.array([[0, 0, 0, 1, 1, 0]], bool)
    m = np.asarray(attention.make_attention_mask(input_mask, mask_ar))[0]
    assert m[:3, :3].all()  # prefix sees all of the prefix
    assert not m[:3, 3:].any()  # ... and none of the suffix
    assert m[3, :4].all() and not m[3, 4]  # suffix token 0 sees prefix + itself
    assert m[4, :5].all()
    assert not m[:, 5].any() and not m[5].any()  # padding neither sees nor is seen


def test_positions_skip_padding_anywhere():
    input_mask = jnp.array([[1, 1, 0, 0, 1, 1]], bool)
    np.testing.assert_array_equal(attention.positions_from_mask(input_mask)[0, [0, 1, 4, 5]], [0, 1, 2, 3])


def test_rope_scores_depend_only_on_relative_position():
    rng = np.random.default_rng(0)
    q = jnp.asarray(rng.normal(size=(1, 1, 1, 16)), jnp.float32)
    k = jnp.asarray(rng.normal(size=(1, 1, 1, 16)), jnp.float32)

    def score(pq, pk):
        rq = attention.apply_rope(q, jnp.array([[pq]]), 10_000.0)
        rk = attention.apply_rope(k, jnp.array([[pk]]), 10_000.0)
        return float(jnp.sum(rq * rk))

    assert abs(score(3, 1) - score(10, 8)) < 1e-4
    assert abs(score(3, 1) - score(3, 2)) > 1e-3
    np.testing.assert_allclose(attention.apply_rope(q, jnp.array([[0]]), 10_000.0), q)  # position 0 is identity


def test_fully_masked_rows_stay_finite():
    q = jnp.ones((1, 2, 2, 4))
    k = v = jnp.ones((1, 3, 1, 4))
    out = attention.dot_product_attention(q, k, v, jnp.zeros((1, 2, 3), bool))
    assert jnp.isfinite(out).all()
