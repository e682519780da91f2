"""The resumable row log of one pipeline stage: an append-only JSONL file of finished rows, keyed by content.

Each line is one JSON object with a "key" (e.g. "sim_office/s0_00003:12-40:21"). A batch of rows is
appended with one write, flushed and fsynced, so a crash leaves at most a torn last line; opening the
log truncates it (that row is redone). A bad line anywhere else is corruption and an error.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

from cast_jax.errors import InputError


class RowLogError(InputError, ValueError):
    """A row log that cannot be read (a corrupted line that is not the torn last one)."""


class RowLog:
    """Finished rows of one stage in `path`, in the order they were written."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self._rows: dict[str, dict[str, Any]] = {}
        self.path.parent.mkdir(parents=True, exist_ok=True)
        if self.path.exists():
            self._load()
        self.written = 0  # rows appended by this object (a resumed run proves what it redid)

    def _load(self) -> None:
        data = self.path.read_bytes()
        offset = 0
        for line in data.splitlines(keepends=True):
            try:
                if not line.endswith(b"\n"):
                    raise ValueError("no newline")
                row = json.loads(line)
                key = row["key"]
            except (ValueError, KeyError, TypeError) as e:
                if offset + len(line) == len(data):  # the torn last line of an interrupted append
                    with self.path.open("r+b") as f:
                        f.truncate(offset)
                    break
                raise RowLogError(f"{self.path}: bad row at byte {offset} ({e}); delete the output folder "
                                  "to start over") from e
            self._rows[key] = row
            offset += len(line)

    def __contains__(self, key: str) -> bool:
        return key in self._rows

    def __len__(self) -> int:
        return len(self._rows)

    def get(self, key: str) -> dict[str, Any] | None:
        return self._rows.get(key)

    def rows(self) -> Iterator[dict[str, Any]]:
        return iter(self._rows.values())

    def append(self, rows: Sequence[dict[str, Any]]) -> None:
        """Appends finished rows (each with a new "key") durably, in one write."""
        rows = [r for r in rows if r["key"] not in self._rows]
        if not rows:
            return
        blob = b"".join(json.dumps(r, sort_keys=True, separators=(",", ":")).encode() + b"\n" for r in rows)
        with self.path.open("ab") as f:
            f.write(blob)
            f.flush()
            os.fsync(f.fileno())
        for r in rows:
            self._rows[r["key"]] = r
        self.written += len(rows)
