"""The answer store (content-addressed, append-only, crash-safe) and the caching backend wrapper.

Layout of a store folder, which holds the answers of one backend (its `name`):

    store.json          {"format": ..., "backend": name}
    <stage>.jsonl       one line per answer: {"id":"<request id>","response":{...VLMResponse...}}
    .lock               held (flock) while a store object has the folder open: one writer at a time

A line counts once its newline is on disk: each batch is appended with a single write, flushed and
fsynced, so a crash (kill -9, power loss) leaves at most a torn last line, which opening the store
truncates (that answer is asked again). A bad line anywhere else is corruption and an error. Only the
ids are read on open; answers are read back from their offsets when asked for.
"""

from __future__ import annotations

import fcntl
import json
import logging
import os
import re
from collections.abc import Iterator, Sequence
from pathlib import Path
from types import TracebackType
from typing import BinaryIO

from cast_jax.augment.vlm.base import (
    STAGE_NAME,
    AnswerError,
    VLMBackend,
    VLMRequest,
    VLMResponse,
    check_responses,
)
from cast_jax.augment.vlm.wrappers import validate_response
from cast_jax.errors import InputError

log = logging.getLogger(__name__)

STORE_FORMAT = "cast_jax.vlm.store/1"
_LINE_START = re.compile(rb'\{"id":"([0-9a-f]{64})","response":')


class StoreError(InputError, ValueError):
    """A store folder that cannot be used as asked (another backend's, in use, or corrupted)."""


class AnswerStore:
    """The answers of backend `backend` under folder `root`, keyed by request id (see the module docstring).

    Use as a context manager, or call `close()`, to release the folder for the next run.
    """

    def __init__(self, root: str | Path, backend: str) -> None:
        self.root, self.backend = Path(root), backend
        self.root.mkdir(parents=True, exist_ok=True)
        self._lock = open(self.root / ".lock", "a")  # noqa: SIM115 -- held until close()
        try:
            fcntl.flock(self._lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            self._lock.close()
            raise StoreError(f"answer store {self.root} is open in another run (or another store object)") from None
        self._files: dict[str, BinaryIO] = {}
        self._index: dict[str, dict[str, int]] = {}
        try:
            self._check_or_write_header()
        except BaseException:
            self.close()
            raise

    def _check_or_write_header(self) -> None:
        header = self.root / "store.json"
        if header.exists():
            try:
                data = json.loads(header.read_text())
            except json.JSONDecodeError as e:
                raise StoreError(f"{header} is not JSON: {e}") from None
            if data.get("format") != STORE_FORMAT:
                raise StoreError(f"{header} is not a {STORE_FORMAT} store header")
            if data.get("backend") != self.backend:
                raise StoreError(
                    f"answer store {self.root} holds answers of backend {data.get('backend')!r}, not "
                    f"{self.backend!r}: use one store folder per backend"
                )
            return
        tmp = header.with_suffix(".json.tmp")
        tmp.write_text(json.dumps({"format": STORE_FORMAT, "backend": self.backend}) + "\n")
        os.replace(tmp, header)
        _fsync_dir(self.root)

    def __enter__(self) -> AnswerStore:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    def close(self) -> None:
        for f in self._files.values():
            f.close()
        self._files.clear()
        self._index.clear()
        self._lock.close()  # releases the flock

    # -- reading -------------------------------------------------------------------------------

    def _stage(self, stage: str) -> tuple[BinaryIO, dict[str, int]]:
        """The stage's file and its index (id -> byte offset), opened and repaired on first use."""
        if self._lock.closed:
            raise ValueError(f"answer store {self.root} is closed")
        if not STAGE_NAME.fullmatch(stage):
            raise ValueError(f"stage must match {STAGE_NAME.pattern}, got {stage!r}")
        if stage not in self._files:
            path = self.root / f"{stage}.jsonl"
            new = not path.exists()
            f: BinaryIO = open(path, "a+b")  # noqa: SIM115 -- kept open for the store's lifetime
            if new:
                _fsync_dir(self.root)
            self._files[stage], self._index[stage] = f, _read_index(f, path)
        return self._files[stage], self._index[stage]

    def get(self, request: VLMRequest) -> VLMResponse | None:
        """The stored answer to `request`, or None."""
        f, index = self._stage(request.stage)
        offset = index.get(request.id)
        if offset is None:
            return None
        f.seek(offset)
        line = f.readline()
        try:
            record = json.loads(line)
            response = VLMResponse.from_json(record["response"])
        except (json.JSONDecodeError, KeyError, TypeError) as e:
            raise StoreError(f"{f.name}: the line at byte {offset} is corrupted ({e})") from None
        if record.get("id") != request.id or response.request_id != request.id:
            raise StoreError(f"{f.name}: the line at byte {offset} is not the answer to {request.id}")
        return response

    def count(self, stage: str) -> int:
        """How many answers of `stage` the store holds."""
        return len(self._stage(stage)[1])

    # -- writing -------------------------------------------------------------------------------

    def put(self, pairs: Sequence[tuple[VLMRequest, VLMResponse]]) -> None:
        """Append the answers of requests not yet stored, durably (one write + fsync per stage file)."""
        by_stage: dict[str, dict[str, VLMResponse]] = {}
        for request, response in pairs:
            if response.request_id != request.id:
                raise ValueError(f"answer for {response.request_id} given as the answer to {request.id}")
            by_stage.setdefault(request.stage, {}).setdefault(request.id, response)
        for stage, responses in by_stage.items():
            f, index = self._stage(stage)
            fresh = {rid: r for rid, r in responses.items() if rid not in index}
            if not fresh:
                continue
            start = f.seek(0, os.SEEK_END)
            lines = [_encode(rid, r) for rid, r in fresh.items()]
            try:
                f.write(b"".join(lines))
                f.flush()
                os.fsync(f.fileno())
            except BaseException:
                f.truncate(start)  # never leave a partial batch in front of the next one
                raise
            offset = start
            for rid, line in zip(fresh, lines, strict=True):
                index[rid] = offset
                offset += len(line)


def _encode(request_id: str, response: VLMResponse) -> bytes:
    body = json.dumps(response.to_json(), ensure_ascii=False, separators=(",", ":"), allow_nan=False)
    return f'{{"id":"{request_id}","response":{body}}}\n'.encode()


def _lines(f: BinaryIO) -> Iterator[tuple[int, bytes]]:
    f.seek(0)
    offset = 0
    for line in f:
        yield offset, line
        offset += len(line)


def _read_index(f: BinaryIO, path: Path) -> dict[str, int]:
    """Ids and offsets of a stage file's answers; truncates a torn last line (see the module docstring)."""
    index: dict[str, int] = {}
    previous: tuple[int, bytes] | None = None
    for offset, line in _lines(f):
        if previous is not None:
            _index_line(index, *previous, path, last=False)
        previous = offset, line
    if previous is not None and not _index_line(index, *previous, path, last=True):
        log.warning("%s: dropping a torn last line at byte %d (an interrupted write)", path, previous[0])
        f.truncate(previous[0])
        f.flush()
        os.fsync(f.fileno())
    return index


def _index_line(index: dict[str, int], offset: int, line: bytes, path: Path, last: bool) -> bool:
    """Index one line; False for a torn last line. Only the last line is parsed in full (the only one
    an interrupted append can tear); the others are read when asked for."""
    match = _LINE_START.match(line)
    whole = line.endswith(b"\n") and match is not None
    if whole and last:
        whole = _parses(line)
    if not whole:
        if last:
            return False
        raise StoreError(f"{path}: the line at byte {offset} is corrupted; move the file away to start over")
    index.setdefault(match.group(1).decode(), offset)  # the first answer stored is the one every run uses
    return True


def _parses(line: bytes) -> bool:
    try:
        json.loads(line)
    except json.JSONDecodeError:
        return False
    return True


def _fsync_dir(path: Path) -> None:
    """Make a new file's directory entry durable (a crash must not lose the file)."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


class CachedBackend:
    """Answers from `store`, sending only missing requests to `backend` (in batches of `batch_size`).

    Every fresh answer is validated (id and schema) before it is stored; valid answers of a batch are
    stored even when another one in it is invalid, then AnswerError is raised. Counters, for proving
    that a resumed run redid nothing:
        calls: batches sent to `backend`; requests_sent: requests in them;
        cache_hits: requests answered without sending (stored, or repeated within one call).
    """

    def __init__(self, backend: VLMBackend, store: AnswerStore, batch_size: int = 64) -> None:
        if store.backend != backend.name:
            raise StoreError(
                f"answer store {store.root} is for backend {store.backend!r}, not {backend.name!r}"
            )
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        self.backend, self.store, self.batch_size = backend, store, batch_size
        self.calls = self.requests_sent = self.cache_hits = 0

    @property
    def name(self) -> str:
        return self.backend.name

    def answer(self, requests: Sequence[VLMRequest]) -> list[VLMResponse]:
        answers: dict[str, VLMResponse] = {}
        missing: dict[str, VLMRequest] = {}
        for request in requests:
            if request.id in answers or request.id in missing:
                self.cache_hits += 1
            elif (stored := self.store.get(request)) is not None:
                answers[request.id] = stored
                self.cache_hits += 1
            else:
                missing[request.id] = request
        pending = list(missing.values())
        for start in range(0, len(pending), self.batch_size):
            answers.update(self._send(pending[start: start + self.batch_size]))
        return [answers[r.id] for r in requests]

    def _send(self, batch: list[VLMRequest]) -> dict[str, VLMResponse]:
        responses = self.backend.answer(batch)
        self.calls += 1
        self.requests_sent += len(batch)
        check_responses(batch, responses, self.name)
        valid: list[tuple[VLMRequest, VLMResponse]] = []
        errors: list[AnswerError] = []
        for request, response in zip(batch, responses, strict=True):
            try:
                validate_response(request, response)
                valid.append((request, response))
            except AnswerError as e:
                errors.append(e)
        self.store.put(valid)
        if errors:
            errors[0].add_note(f"{len(errors)} of {len(batch)} answers in the batch were invalid; "
                               f"the {len(valid)} valid ones are stored")
            raise errors[0]
        return {r.id: response for r, response in valid}

