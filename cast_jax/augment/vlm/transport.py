"""Transient versus permanent request failures, and the retry policy: exponential backoff with full jitter
that honours a server's Retry-After, for a bounded number of attempts.

Clients raise `TransientError` for what may pass by itself (HTTP 429, 5xx, timeouts, dropped connections)
and `PermanentError` for what will not (other 4xx: a bad key, an unknown model). `with_retries` retries only
the former; its last error's reason is what the answer store records for a request that exhausted them.
"""

from __future__ import annotations

import dataclasses
import email.utils
import random
import time
from collections.abc import Callable
from typing import TypeVar

T = TypeVar("T")


class RequestFailed(Exception):
    """One request could not be answered; `reason` is safe to store and print (secrets redacted)."""

    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason


class TransientError(RequestFailed):
    """Worth retrying; `retry_after` is the server's wait in seconds, when it gave one."""

    def __init__(self, reason: str, retry_after: float | None = None) -> None:
        super().__init__(reason)
        self.retry_after = retry_after


class PermanentError(RequestFailed):
    """Retrying the same request cannot help."""


RETRY_STATUS = frozenset({408, 409, 429, 500, 502, 503, 504})


def status_error(status: int, detail: str, retry_after: float | None = None) -> RequestFailed:
    """The error for an HTTP status that is not success."""
    reason = f"HTTP {status}: {detail[:300]}"
    if status in RETRY_STATUS or status >= 500:
        return TransientError(reason, retry_after)
    return PermanentError(reason)


def parse_retry_after(value: str | None, now: float | None = None) -> float | None:
    """Seconds from a Retry-After header (delta-seconds, fractional accepted, or an HTTP date); None if absent."""
    if not value:
        return None
    try:
        return max(0.0, float(value))
    except ValueError:
        pass
    try:
        when = email.utils.parsedate_to_datetime(value).timestamp()
    except (TypeError, ValueError):
        return None
    return max(0.0, when - (time.time() if now is None else now))


@dataclasses.dataclass(frozen=True)
class RetryPolicy:
    """`max_attempts` tries in all; the wait before try n+1 is uniform in [0, min(max_delay, base * 2**n)]
    (full jitter spreads retries of many workers), and never less than the server's Retry-After."""

    max_attempts: int = 6
    base_delay: float = 0.5
    max_delay: float = 30.0

    def delay(self, attempt: int, retry_after: float | None, rng: random.Random) -> float:
        """Seconds to wait after failed try `attempt` (0-based)."""
        backoff = rng.uniform(0.0, min(self.max_delay, self.base_delay * 2.0 ** attempt))
        return backoff if retry_after is None else max(backoff, retry_after)


def with_retries(call: Callable[[], T], policy: RetryPolicy, rng: random.Random,
                 sleep: Callable[[float], None] = time.sleep) -> tuple[T, int]:
    """`call()`'s result and the tries it took; the last TransientError after `policy.max_attempts` tries
    (its reason saying so), or the first PermanentError."""
    for attempt in range(policy.max_attempts):
        try:
            return call(), attempt + 1
        except TransientError as e:
            if attempt + 1 == policy.max_attempts:
                raise TransientError(f"{e.reason} (gave up after {policy.max_attempts} tries)") from None
            sleep(policy.delay(attempt, e.retry_after, rng))
    raise ValueError(f"max_attempts must be >= 1, got {policy.max_attempts}")
