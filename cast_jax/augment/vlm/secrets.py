"""API keys: looked up from the environment or a key file, and redacted from every text the project writes.

A key is read only when a backend is built, is never part of a backend's name, config, store or report, and
every message that may quote a provider's reply or a URL goes through `redact` first. `RedactingFilter`
applies the same to log records, for libraries that log requests.
"""

from __future__ import annotations

import logging
import os
import threading
from collections.abc import Sequence
from pathlib import Path

from cast_jax.errors import ConfigError

_KNOWN: set[str] = set()
_LOCK = threading.Lock()
REDACTED = "[REDACTED]"
MIN_SECRET_LENGTH = 8  # shorter values would redact ordinary words


class MissingKeyError(ConfigError):
    """No API key where the backend expects one."""


def register(secret: str) -> str:
    """Remember `secret` so that `redact` removes it from any text; returns it."""
    if len(secret) >= MIN_SECRET_LENGTH:
        with _LOCK:
            _KNOWN.add(secret)
    return secret


def redact(text: str) -> str:
    """`text` with every registered secret replaced by [REDACTED]."""
    with _LOCK:
        known = sorted(_KNOWN, key=len, reverse=True)
    for secret in known:
        text = text.replace(secret, REDACTED)
    return text


def api_key(env_vars: Sequence[str], key_file: str = "", required: bool = True, what: str = "") -> str | None:
    """The key from `key_file` (config field vlm.api_key_file) or the first set variable of `env_vars`.

    Raises MissingKeyError naming both places when `required` and none is found; None when not required.
    """
    if key_file:
        path = Path(key_file).expanduser()
        try:
            key = path.read_text().strip()
        except OSError as e:
            raise MissingKeyError(f"--config.vlm.api_key_file={key_file}: cannot read it ({e.strerror})") from None
        if not key:
            raise MissingKeyError(f"--config.vlm.api_key_file={key_file} is empty")
        return register(key)
    for name in env_vars:
        if value := os.environ.get(name, "").strip():
            return register(value)
    if required:
        raise MissingKeyError(f"{what or 'this backend'} needs an API key: set {' or '.join(env_vars)} in the "
                              "environment, or --config.vlm.api_key_file=PATH")
    return None


class RedactingFilter(logging.Filter):
    """Rewrites a record's message with `redact` (install on handlers that may see request details)."""

    def filter(self, record: logging.LogRecord) -> bool:
        message = record.getMessage()
        clean = redact(message)
        if clean != message:
            record.msg, record.args = clean, None
        return True
