"""The answer store (content-addressed, append-only, crash-safe) and the caching backend wrapper.

Layout of a store folder, which holds the answers of one backend (its `name`):

    store.json          {"format": ..., "backend": name}
    <stage>.jsonl       one line per answer: {"id":"<request id>","response":{...VLMResponse...},"wire":"<wire id>"}
                        (the wire id, what the VLM was shown, lets a request that shows the same be answered
                        from the store without paying again; lines written without it are keyed by id only)
    failed.jsonl        requests that could not be answered: {"id","stage","kind","reason","attempts"}, where
                        kind is "failed" (retries exhausted, or the provider refused) or "rejected" (every
                        answer invalid); an entry answers nothing, so the next run asks again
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
import threading
from collections.abc import Iterator, Sequence
from pathlib import Path
from types import TracebackType
from typing import BinaryIO

from cast_jax.augment.vlm.base import (
    STAGE_NAME,
    AnswerError,
    RequestsFailed,
    StreamingBackend,
    VLMBackend,
    VLMRequest,
    VLMResponse,
    check_responses,
)
from cast_jax.augment.vlm.wrappers import validate_response
from cast_jax.errors import InputError

log = logging.getLogger(__name__)

STORE_FORMAT = "cast_jax.vlm.store/1"
FAILURES = "failed.jsonl"
_LINE_START = re.compile(rb'\{"id":"([0-9a-f]{64})","response":')
_LINE_WIRE = re.compile(rb',"wire":"([0-9a-f]{64})"\}\n\Z')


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
        self._wire: dict[str, dict[str, int]] = {}  # per stage: wire id -> offset of its first answer
        self._write_lock = threading.Lock()  # streaming backends store answers from their worker threads
        self.failures: dict[str, dict[str, object]] = {}  # request id -> its latest failure record
        try:
            self._check_or_write_header()
            self._read_failures()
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

    def _read_failures(self) -> None:
        path = self.root / FAILURES
        if not path.exists():
            return
        for line in path.read_bytes().splitlines(keepends=True):
            if line.endswith(b"\n") and _parses(line):  # a torn last line is a failure not recorded: harmless
                record = json.loads(line)
                self.failures[record["id"]] = record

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
            self._wire[stage] = {}
            self._files[stage], self._index[stage] = f, _read_index(f, path, self._wire[stage])
        return self._files[stage], self._index[stage]

    def get(self, request: VLMRequest) -> VLMResponse | None:
        """The stored answer to `request`, or None."""
        f, index = self._stage(request.stage)
        offset = index.get(request.id)
        if offset is None:
            return None
        return self._read(f, offset, request)

    def get_same(self, request: VLMRequest) -> VLMResponse | None:
        """A stored answer to another request that showed the VLM the same (same wire id), or None."""
        f, _ = self._stage(request.stage)
        offset = self._wire[request.stage].get(request.wire_id)
        return None if offset is None else _response_at(f, offset)[1]

    def _read(self, f: BinaryIO, offset: int, request: VLMRequest) -> VLMResponse:
        record_id, response = _response_at(f, offset)
        if record_id != request.id or response.request_id != request.id:
            raise StoreError(f"{f.name}: the line at byte {offset} is not the answer to {request.id}")
        return response

    def count(self, stage: str) -> int:
        """How many answers of `stage` the store holds."""
        return len(self._stage(stage)[1])

    def responses(self, stage: str) -> Iterator[VLMResponse]:
        """Every stored answer of `stage`, in the order stored."""
        f, index = self._stage(stage)
        with self._write_lock:
            for offset in sorted(index.values()):
                yield _response_at(f, offset)[1]

    def outstanding_failures(self) -> list[dict[str, object]]:
        """Failure records of requests still without an answer (what the next run asks again)."""
        return [r for r in self.failures.values()
                if str(r["id"]) not in self._stage(str(r["stage"]))[1]]

    # -- writing -------------------------------------------------------------------------------

    def record_failure(self, request: VLMRequest, kind: str, reason: str, attempts: int) -> None:
        """Append why `request` has no answer (durably); the request stays unanswered."""
        record = {"id": request.id, "stage": request.stage, "kind": kind, "reason": reason, "attempts": attempts}
        line = (json.dumps(record, ensure_ascii=False, separators=(",", ":")) + "\n").encode()
        with self._write_lock, open(self.root / FAILURES, "ab") as f:
            f.write(line)
            f.flush()
            os.fsync(f.fileno())
            self.failures[request.id] = record

    def put(self, pairs: Sequence[tuple[VLMRequest, VLMResponse]]) -> None:
        """Append the answers of requests not yet stored, durably (one write + fsync per stage file)."""
        with self._write_lock:
            self._put(pairs)

    def _put(self, pairs: Sequence[tuple[VLMRequest, VLMResponse]]) -> None:
        by_stage: dict[str, dict[str, tuple[VLMRequest, VLMResponse]]] = {}
        for request, response in pairs:
            if response.request_id != request.id:
                raise ValueError(f"answer for {response.request_id} given as the answer to {request.id}")
            by_stage.setdefault(request.stage, {}).setdefault(request.id, (request, response))
        for stage, responses in by_stage.items():
            f, index = self._stage(stage)
            fresh = {rid: pair for rid, pair in responses.items() if rid not in index}
            if not fresh:
                continue
            start = f.seek(0, os.SEEK_END)
            lines = [_encode(rid, r, q.wire_id) for rid, (q, r) in fresh.items()]
            try:
                f.write(b"".join(lines))
                f.flush()
                os.fsync(f.fileno())
            except BaseException:
                f.truncate(start)  # never leave a partial batch in front of the next one
                raise
            offset = start
            for (rid, (request, _)), line in zip(fresh.items(), lines, strict=True):
                index[rid] = offset
                self._wire[stage].setdefault(request.wire_id, offset)
                offset += len(line)


def _response_at(f: BinaryIO, offset: int) -> tuple[object, VLMResponse]:
    """(the line's request id, its answer) of the stage-file line at `offset`; StoreError if it is corrupted."""
    f.seek(offset)
    try:
        record = json.loads(f.readline())
        return record.get("id"), VLMResponse.from_json(record["response"])
    except (json.JSONDecodeError, KeyError, TypeError, AttributeError) as e:
        raise StoreError(f"{f.name}: the line at byte {offset} is corrupted ({e})") from None


def _encode(request_id: str, response: VLMResponse, wire_id: str) -> bytes:
    body = json.dumps(response.to_json(), ensure_ascii=False, separators=(",", ":"), allow_nan=False)
    return f'{{"id":"{request_id}","response":{body},"wire":"{wire_id}"}}\n'.encode()


def _lines(f: BinaryIO) -> Iterator[tuple[int, bytes]]:
    f.seek(0)
    offset = 0
    for line in f:
        yield offset, line
        offset += len(line)


def _read_index(f: BinaryIO, path: Path, wire: dict[str, int]) -> dict[str, int]:
    """Ids and offsets of a stage file's answers; truncates a torn last line (see the module docstring)."""
    index: dict[str, int] = {}
    previous: tuple[int, bytes] | None = None
    for offset, line in _lines(f):
        if previous is not None:
            _index_line(index, wire, *previous, path, last=False)
        previous = offset, line
    if previous is not None and not _index_line(index, wire, *previous, path, last=True):
        log.warning("%s: dropping a torn last line at byte %d (an interrupted write)", path, previous[0])
        f.truncate(previous[0])
        f.flush()
        os.fsync(f.fileno())
    return index


def _index_line(index: dict[str, int], wire: dict[str, int], offset: int, line: bytes, path: Path,
                last: bool) -> bool:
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
    if (same := _LINE_WIRE.search(line)) is not None:
        wire.setdefault(same.group(1).decode(), offset)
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
    stored even when another one in it is invalid, then AnswerError is raised. A `StreamingBackend`
    (the network ones) hands over each answer as it arrives, and it is stored at once; requests it could
    not answer are recorded in the store's failure log. Counters, for proving that a resumed run redid
    nothing:
        calls: batches sent to `backend`; requests_sent: requests in them;
        cache_hits: requests answered without sending (stored, or repeated within one call);
        failed: requests of this run left unanswered (recorded; the next run asks them again).
    """

    def __init__(self, backend: VLMBackend, store: AnswerStore, batch_size: int = 64) -> None:
        if store.backend != backend.name:
            raise StoreError(
                f"answer store {store.root} is for backend {store.backend!r}, not {backend.name!r}"
            )
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        self.backend, self.store, self.batch_size = backend, store, batch_size
        self.calls = self.requests_sent = self.cache_hits = self.failed = 0

    @property
    def name(self) -> str:
        return self.backend.name

    def answer(self, requests: Sequence[VLMRequest]) -> list[VLMResponse]:
        """One answer per request, in order; RequestsFailed (after storing the others) if any has none."""
        answers = self.answer_available(requests)
        missing = sum(a is None for a in answers)
        if missing:
            raise RequestsFailed(f"{missing} of {len(requests)} requests to {self.name} have no answer; see "
                                 f"{self.store.root / FAILURES}")
        return [a for a in answers if a is not None]

    def answer_available(self, requests: Sequence[VLMRequest]) -> list[VLMResponse | None]:
        """The answer to each request, or None where a streaming backend could not give one (recorded)."""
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
            batch = pending[start: start + self.batch_size]
            answers.update(self._stream(batch) if isinstance(self.backend, StreamingBackend) else self._send(batch))
        return [answers.get(r.id) for r in requests]

    def usage(self, stages: Sequence[str]) -> dict[str, object]:
        """The provider-reported usage summed over every stored answer of `stages` (whichever run paid for it);
        cost None when some answer has none (oracles)."""
        answers = tokens_in = tokens_out = 0
        cost: float | None = 0.0
        for stage in stages:
            for response in self.store.responses(stage):
                answers += 1
                tokens_in += response.input_tokens or 0
                tokens_out += response.output_tokens or 0
                cost = None if cost is None or response.cost_usd is None else cost + response.cost_usd
        return {"backend": self.name, "answers": answers, "input_tokens": tokens_in, "output_tokens": tokens_out,
                "cost_usd": None if cost is None else round(cost, 6),
                "unanswered": len(self.store.outstanding_failures())}

    def _stream(self, batch: list[VLMRequest]) -> dict[str, VLMResponse]:
        """Sends one request per wire id: the others that show the VLM the same get copies of its answer
        (as do requests whose wire id already has a stored answer), at no cost."""
        answers: dict[str, VLMResponse] = {}
        groups: dict[str, list[VLMRequest]] = {}
        for request in batch:
            if (same := self.store.get_same(request)) is not None:
                answers[request.id] = self._copy(request, same)
                self.cache_hits += 1
            else:
                groups.setdefault(request.wire_id, []).append(request)

        def on_answer(request: VLMRequest, response: VLMResponse) -> None:
            try:
                validate_response(request, response)
            except AnswerError as e:
                on_failure(request, "rejected", str(e), 1)
                return
            self.store.put([(request, response)])
            answers[request.id] = response
            for other in groups[request.wire_id][1:]:
                answers[other.id] = self._copy(other, response)

        def on_failure(request: VLMRequest, kind: str, reason: str, attempts: int) -> None:
            for other in groups[request.wire_id]:
                self.store.record_failure(other, kind, reason, attempts)
                self.failed += 1

        sent = [group[0] for group in groups.values()]
        self.cache_hits += len(batch) - len(answers) - len(sent)
        if sent:
            self.calls += 1
            self.requests_sent += len(sent)
            self.backend.answer_each(sent, on_answer, on_failure)
        return answers

    def _copy(self, request: VLMRequest, response: VLMResponse) -> VLMResponse:
        """`response` stored as the answer to `request` too; unpaid (no tokens), naming the answer it copies."""
        copy = VLMResponse(request.id, response.answer, response.raw, response.backend, 0, 0,
                           None if response.cost_usd is None else 0.0, {"same_as": response.request_id})
        self.store.put([(request, copy)])
        return copy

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

