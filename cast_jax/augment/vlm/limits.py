"""Requests-per-minute and tokens-per-minute limits shared by a backend's worker threads.

Each limit is a token bucket that holds a minute's allowance and refills continuously, so a burst of up
to one minute's worth goes out at once and the long-run rate never passes the limit. Concurrency itself
is bounded by the backend's worker pool (vlm.concurrency).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable


class _Bucket:
    def __init__(self, per_minute: float, clock: Callable[[], float]) -> None:
        self.rate, self.capacity, self.level, self.clock = per_minute / 60.0, per_minute, per_minute, clock
        self.stamp = clock()

    def wait_time(self, amount: float) -> float:
        """Seconds until `amount` is available (0 when it is, and then it is taken)."""
        now = self.clock()
        self.level = min(self.capacity, self.level + (now - self.stamp) * self.rate)
        self.stamp = now
        amount = min(amount, self.capacity)  # a request larger than a minute's allowance waits for a full bucket
        # After sleeping the computed wait, rounding can leave the level a hair short: count that as there.
        if self.level >= amount * (1 - 1e-9):
            self.level = max(0.0, self.level - amount)
            return 0.0
        return (amount - self.level) / self.rate


class RateLimiter:
    """Blocks `acquire(tokens)` until one more request of `tokens` fits both limits (0 = no limit)."""

    def __init__(self, requests_per_minute: float = 0, tokens_per_minute: float = 0,
                 clock: Callable[[], float] = time.monotonic, sleep: Callable[[float], None] = time.sleep) -> None:
        if requests_per_minute < 0 or tokens_per_minute < 0:
            raise ValueError("rate limits must be >= 0 (0 = none)")
        self._requests = _Bucket(requests_per_minute, clock) if requests_per_minute else None
        self._tokens = _Bucket(tokens_per_minute, clock) if tokens_per_minute else None
        self._lock, self._sleep = threading.Lock(), sleep

    def acquire(self, tokens: int) -> None:
        for bucket, amount in ((self._requests, 1.0), (self._tokens, float(tokens))):
            if bucket is None:
                continue
            while True:
                with self._lock:
                    wait = bucket.wait_time(amount)
                if wait <= 0:
                    break
                self._sleep(wait)
