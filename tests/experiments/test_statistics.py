"""Wilson and Newcombe intervals: published values, and properties over every (k, n)."""

from __future__ import annotations

import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from cast_jax.experiments.statistics import newcombe, wilson


def test_wilson_matches_published_values():
    # Newcombe (1998), Table I: 81/263 -> 0.2553 to 0.3662; 0/10 -> 0 to 0.2775; 10/10 -> 0.7225 to 1.
    for (k, n), (low, high) in {(81, 263): (0.2553, 0.3662), (0, 10): (0.0, 0.2775),
                                (10, 10): (0.7225, 1.0), (15, 148): (0.0624, 0.1605)}.items():
        interval = wilson(k, n)
        assert interval.estimate == k / n
        assert interval.low == pytest.approx(low, abs=1e-4) and interval.high == pytest.approx(high, abs=1e-4)


def test_newcombe_matches_published_values():
    # Newcombe (1998), Table II, method 10: 56/70 - 48/80 = 0.2 in [0.0524, 0.3339]; 9/10 - 3/10 in [0.1705, 0.8090].
    for (k1, n1, k2, n2), (d, low, high) in {(56, 70, 48, 80): (0.2, 0.0524, 0.3339),
                                             (9, 10, 3, 10): (0.6, 0.1705, 0.8090)}.items():
        interval = newcombe(k1, n1, k2, n2)
        assert interval.estimate == pytest.approx(d)
        assert interval.low == pytest.approx(low, abs=1e-4) and interval.high == pytest.approx(high, abs=1e-4)


@st.composite
def proportion(draw) -> tuple[int, int]:
    n = draw(st.integers(1, 2000))
    return draw(st.integers(0, n)), n


@given(proportion())
def test_wilson_holds_the_estimate_inside_the_unit_interval(kn):
    k, n = kn
    interval = wilson(k, n)
    assert 0.0 <= interval.low <= interval.estimate <= interval.high <= 1.0
    assert interval.high - interval.low > 0  # never a zero-width interval, even at k = 0 or k = n


@given(proportion())
def test_wilson_is_symmetric_under_swapping_successes_and_failures(kn):
    k, n = kn
    a, b = wilson(k, n), wilson(n - k, n)
    assert a.low == pytest.approx(1 - b.high, abs=1e-12) and a.high == pytest.approx(1 - b.low, abs=1e-12)


@given(st.integers(1, 500), st.integers(2, 10))
def test_wilson_narrows_with_more_trials_at_the_same_rate(n, factor):
    k = n // 3
    small, large = wilson(k, n), wilson(k * factor, n * factor)
    assert large.high - large.low < small.high - small.low


@given(proportion(), proportion())
def test_newcombe_holds_the_difference_and_flips_with_the_arms(a, b):
    (k1, n1), (k2, n2) = a, b
    d, flipped = newcombe(k1, n1, k2, n2), newcombe(k2, n2, k1, n1)
    assert -1.0 <= d.low <= d.estimate <= d.high <= 1.0
    assert math.isclose(d.estimate, k1 / n1 - k2 / n2)
    assert d.low == pytest.approx(-flipped.high, abs=1e-12) and d.high == pytest.approx(-flipped.low, abs=1e-12)


@pytest.mark.parametrize(("k", "n"), [(-1, 5), (6, 5), (0, 0)])
def test_impossible_counts_are_refused(k, n):
    with pytest.raises(ValueError, match="0 <= k <= n and n >= 1"):
        wilson(k, n)
