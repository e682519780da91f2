"""The answer store (crash safety, locking, one backend per folder) and CachedBackend (send once, resume)."""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import pytest

from cast_jax.augment import prompts
from cast_jax.augment.vlm import (
    AnswerError,
    AnswerStore,
    CachedBackend,
    NoisyOracleBackend,
    StoreError,
    VLMRequest,
    VLMResponse,
)


def summarize_requests(n: int) -> list[VLMRequest]:
    return [prompts.summarize_request([f"description {i}"], {"trajectory": "t", "start": i, "end": i + 9})
            for i in range(n)]


class Counting:
    """A summarize backend that counts what it is sent; `fail_on_batch` makes that batch raise (a crash)."""

    name = "counting"

    def __init__(self, fail_on_batch: int | None = None, bad: frozenset[str] = frozenset()) -> None:
        self.batches: list[list[str]] = []
        self.fail_on_batch, self.bad = fail_on_batch, bad

    def answer(self, requests: Sequence[VLMRequest]) -> list[VLMResponse]:
        self.batches.append([r.id for r in requests])
        if len(self.batches) == self.fail_on_batch:
            raise ConnectionError("the service went away")
        return [VLMResponse(r.id, {"instructions": [] if r.id in self.bad else [f"move to {r.ref['start']}"]},
                            "raw", self.name, input_tokens=10, meta={"n": r.ref["start"]})
                for r in requests]

    @property
    def sent(self) -> list[str]:
        return [rid for batch in self.batches for rid in batch]


def answer_with(backend: Counting, requests: list[VLMRequest], root: Path, batch_size: int = 4
                ) -> tuple[list[VLMResponse], CachedBackend]:
    """One run: open the store, answer, close (as a pipeline run would)."""
    with AnswerStore(root, backend.name) as store:
        cached = CachedBackend(backend, store, batch_size=batch_size)
        return cached.answer(requests), cached


def test_store_round_trip(tmp_path: Path) -> None:
    reqs = summarize_requests(3)
    answers = Counting().answer(reqs)
    with AnswerStore(tmp_path, "counting") as store:
        store.put(list(zip(reqs[:2], answers[:2], strict=True)))
        store.put([(reqs[0], answers[0])])  # already stored: not written twice
    with AnswerStore(tmp_path, "counting") as store:
        assert [store.get(r) for r in reqs] == [*answers[:2], None]
        assert store.count("summarize") == 2 and store.count("describe") == 0
    assert len((tmp_path / "summarize.jsonl").read_text().splitlines()) == 2
    with AnswerStore(tmp_path, "counting") as store, pytest.raises(ValueError, match="given as the answer"):
        store.put([(reqs[0], answers[1])])


@pytest.mark.parametrize("tail", [b'{"id":"', b'{"id":"' + b"a" * 64 + b'","response":{"answer"',
                                  b"\0\0\0\0", b"{}\n"])
def test_store_survives_a_torn_last_line(tmp_path: Path, tail: bytes) -> None:
    reqs = summarize_requests(3)
    answers = Counting().answer(reqs)
    with AnswerStore(tmp_path, "counting") as store:
        store.put(list(zip(reqs[:2], answers[:2], strict=True)))
    path = tmp_path / "summarize.jsonl"
    good = path.read_bytes()
    with open(path, "ab") as f:  # what kill -9 (or a power cut) in the middle of an append leaves
        f.write(tail)
    with AnswerStore(tmp_path, "counting") as store:
        assert [store.get(r) for r in reqs] == [*answers[:2], None]
        assert path.read_bytes() == good
        store.put([(reqs[2], answers[2])])
    with AnswerStore(tmp_path, "counting") as store:
        assert [store.get(r) for r in reqs] == answers


def test_store_refuses_corruption_other_backends_and_a_second_writer(tmp_path: Path) -> None:
    reqs = summarize_requests(2)
    with AnswerStore(tmp_path, "counting") as store:
        store.put(list(zip(reqs, Counting().answer(reqs), strict=True)))
        with pytest.raises(StoreError, match="open in another run"):
            AnswerStore(tmp_path, "counting")
        other = Counting()
        other.name = "other"
        with pytest.raises(StoreError, match="is for backend 'counting', not 'other'"):
            CachedBackend(other, store)
    with pytest.raises(StoreError, match="holds answers of backend 'counting'"):
        AnswerStore(tmp_path, "other")
    path = tmp_path / "summarize.jsonl"
    path.write_bytes(b"garbage\n" + path.read_bytes())
    with pytest.raises(StoreError, match="byte 0 is corrupted"), AnswerStore(tmp_path, "counting") as store:
        store.get(reqs[0])


def test_noisy_oracle_settings_get_their_own_store(tmp_path: Path) -> None:
    names = {NoisyOracleBackend(0.6).name, NoisyOracleBackend(0.7).name, NoisyOracleBackend(0.6, seed=1).name}
    assert len(names) == 3
    AnswerStore(tmp_path, NoisyOracleBackend(0.6).name).close()
    with pytest.raises(StoreError, match="holds answers"):
        AnswerStore(tmp_path, NoisyOracleBackend(0.7).name)


def test_cached_backend_sends_each_request_once_across_runs(tmp_path: Path) -> None:
    reqs = summarize_requests(10)
    backend = Counting()
    first, run1 = answer_with(backend, [*reqs[:6], reqs[0]], tmp_path)  # a repeat within one call
    assert (run1.calls, run1.requests_sent, run1.cache_hits) == (2, 6, 1)
    assert [len(b) for b in backend.batches] == [4, 2]
    answers, run2 = answer_with(backend, reqs, tmp_path)
    assert (run2.calls, run2.requests_sent, run2.cache_hits) == (1, 4, 6)
    assert sorted(backend.sent) == sorted(r.id for r in reqs)  # each request sent exactly once
    assert answers[:6] == first[:6] and [a.request_id for a in answers] == [r.id for r in reqs]
    again, run3 = answer_with(backend, reqs[::-1], tmp_path)
    assert (run3.calls, run3.requests_sent, run3.cache_hits) == (0, 0, 10) and again == answers[::-1]


def test_a_crashed_run_resumes_without_redoing_stored_batches(tmp_path: Path) -> None:
    reqs = summarize_requests(10)
    crashing = Counting(fail_on_batch=2)
    with pytest.raises(ConnectionError):
        answer_with(crashing, reqs, tmp_path)
    resumed = Counting()
    answers, run = answer_with(resumed, reqs, tmp_path)
    assert run.requests_sent == 6 and set(resumed.sent) == {r.id for r in reqs[4:]}
    assert answers == Counting().answer(reqs)


def test_invalid_answers_are_not_stored_but_their_batch_mates_are(tmp_path: Path) -> None:
    reqs = [prompts.counterfactual_request(b"\xff\xd8\xff", [], [], "stop", {"frame": i}) for i in range(3)]

    class HalfWrong(Counting):
        def answer(self, requests: Sequence[VLMRequest]) -> list[VLMResponse]:
            self.batches.append([r.id for r in requests])
            # "stop" is the executed command, outside every request's enum: frames 1 and 2 answer wrongly.
            commands = ["stop" if r.ref["frame"] else "go forward" for r in requests]
            return [VLMResponse(r.id, {"counterfactuals": [{"atomic_command": c, "instruction": "x",
                                                            "reasoning": "y"}]}, "", self.name)
                    for r, c in zip(requests, commands, strict=True)]

    backend = HalfWrong()
    with pytest.raises(AnswerError, match=r"outside the enum") as e:
        answer_with(backend, reqs, tmp_path)
    assert e.value.request_id == reqs[1].id and "2 of 3 answers in the batch were invalid" in str(e.value.__notes__)
    with pytest.raises(AnswerError):
        answer_with(backend, reqs, tmp_path)
    assert backend.batches[1] == [reqs[1].id, reqs[2].id]  # the valid answer was kept


WRITER = """
import sys
from cast_jax.augment import prompts
from cast_jax.augment.vlm import AnswerStore, VLMResponse
with AnswerStore(sys.argv[1], "counting") as store:
    for batch in range(10**6):
        reqs = [prompts.summarize_request(["d"], {"start": batch, "i": i}) for i in range(50)]
        store.put([(r, VLMResponse(r.id, {"instructions": ["x" * 500]}, "", "counting")) for r in reqs])
        if batch == 0:
            print("ready", flush=True)
"""


def test_store_survives_kill_9(tmp_path: Path) -> None:
    writer = subprocess.Popen([sys.executable, "-c", WRITER, str(tmp_path)], stdout=subprocess.PIPE, text=True)
    try:
        assert writer.stdout is not None and writer.stdout.readline() == "ready\n"
        time.sleep(0.2)
    finally:
        writer.send_signal(signal.SIGKILL)
        writer.wait()
    with AnswerStore(tmp_path, "counting") as store:  # the kill released the lock
        count = store.count("summarize")
        assert count >= 50
        batch = count // 50 - 1  # the last batch that is surely whole
        reqs = [prompts.summarize_request(["d"], {"start": batch, "i": i}) for i in range(50)]
        assert all(store.get(r).answer == {"instructions": ["x" * 500]} for r in reqs)
