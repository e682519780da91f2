"""The requests- and tokens-per-minute limiter, on a fake clock: the long-run rate never passes a limit."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cast_jax.augment.vlm.limits import RateLimiter


class FakeClock:
    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now

    def sleep(self, seconds: float) -> None:
        assert seconds > 0
        self.now += seconds


@settings(max_examples=60, deadline=None)
@given(rpm=st.integers(1, 120), tpm=st.integers(0, 5000),
       sizes=st.lists(st.integers(1, 800), min_size=1, max_size=150))
def test_every_interval_stays_within_a_minutes_burst_plus_the_rate(rpm, tpm, sizes):
    clock = FakeClock()
    limiter = RateLimiter(rpm, tpm, clock=clock, sleep=clock.sleep)
    sent = []
    for size in sizes:
        limiter.acquire(size)
        sent.append((clock.now, min(size, tpm) if tpm else size))
    # A token bucket of a minute's capacity: any interval [a, b] holds at most capacity + rate * (b - a).
    times = np.array([t for t, _ in sent])
    tokens = np.concatenate([[0], np.cumsum([n for _, n in sent])])
    i, j = np.triu_indices(len(sent))
    span = times[j] - times[i]
    assert np.all(j - i + 1 <= rpm + rpm * span / 60 + 1e-6)
    if tpm:
        assert np.all(tokens[j + 1] - tokens[i] <= tpm + tpm * span / 60 + 1e-6)


def test_no_limits_never_wait():
    clock = FakeClock()
    limiter = RateLimiter(0, 0, clock=clock, sleep=clock.sleep)
    for _ in range(1000):
        limiter.acquire(10_000)
    assert clock.now == 0.0


def test_a_burst_then_the_rate():
    clock = FakeClock()
    limiter = RateLimiter(60, clock=clock, sleep=clock.sleep)
    for _ in range(60):  # a minute's allowance goes out at once
        limiter.acquire(1)
    assert clock.now == 0.0
    for _ in range(30):  # then one per second
        limiter.acquire(1)
    assert clock.now == pytest.approx(30.0)


def test_negative_limits_are_refused():
    with pytest.raises(ValueError, match=">= 0"):
        RateLimiter(-1, 0)
