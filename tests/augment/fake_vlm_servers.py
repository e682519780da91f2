"""Fake VLM servers on 127.0.0.1 for the network backends' tests: an OpenAI-compatible chat-completions
endpoint and the Gemini REST API (generateContent, files, batches), both answering with the oracle's
answers and injecting faults into a seeded share of the requests.

A wire request carries no `ref`, so the server finds its answer by the request's content: `wire_key`
(prompt text and image bytes) into a table recorded from an oracle run over the same data (`OracleAnswers`).
Since every answer equals the oracle's, the prompts of later stages (built from earlier answers) are the
oracle run's too.

Faults: a request identity drawn for faults (probability `rate`) gets one or two faulty attempts, each one of
`FAULTS`, before its good answer; a re-ask (the same first turn, a correction appended) is the next attempt.
`successes[key]` counts the good answers sent, the figure the tests hold to one per identity.
"""

from __future__ import annotations

import base64
import contextlib
import hashlib
import http.server
import json
import random
import re
import threading
import time
from collections import Counter
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

from cast_jax.augment.vlm import VLMRequest, VLMResponse

FAULTS = ("429", "500", "timeout", "drop", "truncated", "schema", "executed")
EXECUTED = re.compile(r'At this point it executed "([a-z ]+)"')


def wire_key(prompt: str, images: Sequence[bytes]) -> str:
    """What identifies a request on the wire: its prompt and images (the id also covers `ref`, never sent)."""
    return hashlib.sha256("\0".join([prompt, *(hashlib.sha256(i).hexdigest() for i in images)]).encode()).hexdigest()


class OracleAnswers:
    """A recording backend around an oracle: wire key -> the oracle's answer, for the fake servers."""

    def __init__(self, inner: Any) -> None:
        self.inner, self.table = inner, {}

    @property
    def name(self) -> str:
        return self.inner.name

    def answer(self, requests: Sequence[VLMRequest]) -> list[VLMResponse]:
        responses = self.inner.answer(requests)
        for request, response in zip(requests, responses, strict=True):
            self.table[wire_key(request.prompt, request.images)] = response.answer
        return responses


class FakeVLM:
    """The shared state of a fake server: answers, the fault plan and counters (thread-safe)."""

    def __init__(self, table: dict[str, Any], rate: float = 0.0, seed: int = 0, sleep_s: float = 1.0,
                 faults: Sequence[str] = FAULTS, hold_after: int | None = None) -> None:
        self.table, self.rate, self.seed, self.sleep_s, self.faults = table, rate, seed, sleep_s, tuple(faults)
        # After `hold_after` successful calls, requests wait unanswered until `release()`, then are dropped
        # (a kill test's moment at which no answer is on its way to the client).
        self.hold_after, self._released = hold_after, threading.Event()
        self.lock = threading.Lock()
        self.attempts: Counter[str] = Counter()
        self.successes: Counter[str] = Counter()
        self.injected: Counter[str] = Counter()
        self.requests = 0
        self.batch_jobs_created = 0
        self.auth_headers: set[str] = set()
        self.files: dict[str, bytes] = {}  # gemini: uploads and batch results
        self.polls: Counter[str] = Counter()  # gemini: batches.get calls per job
        self.display_names: dict[str, str] = {}  # gemini: job -> its display name
        self.lost_create_replies = 0  # gemini: creates whose job is made but whose reply is dropped

    def plan(self, key: str) -> list[str]:
        rng = random.Random(f"{self.seed}:{key}")
        if rng.random() >= self.rate:
            return []
        return [rng.choice(self.faults) for _ in range(rng.choice((1, 2)))]

    def held(self) -> bool:
        """True, once released, for a request that arrived while the server was holding: drop it unanswered."""
        with self.lock:
            holding = self.hold_after is not None and sum(self.successes.values()) >= self.hold_after
        if holding:
            self._released.wait(120)
        return holding

    def release(self) -> None:
        """Ends holding: held requests are dropped, later ones answered."""
        self.hold_after = None
        self._released.set()

    def next_fault(self, key: str) -> str | None:
        with self.lock:
            self.requests += 1
            attempt = self.attempts[key]
            self.attempts[key] += 1
        plan = self.plan(key)
        fault = plan[attempt] if attempt < len(plan) else None
        if fault:
            with self.lock:
                self.injected[fault] += 1
        return fault

    def success(self, key: str) -> None:
        with self.lock:
            self.successes[key] += 1

    def answer_text(self, key: str, prompt: str, fault: str | None) -> str:
        """The answer's JSON text, spoilt as the fault says."""
        answer = self.table[key]
        if fault == "truncated":
            text = json.dumps(answer)
            return text[: len(text) // 2]
        if fault == "schema" or (fault == "executed" and "counterfactuals" not in answer):
            return json.dumps({"unexpected": True})
        if fault == "executed":
            executed = EXECUTED.search(prompt)
            items = [dict(i) for i in answer["counterfactuals"]] or [{"instruction": "stop here", "reasoning": ""}]
            items[0]["atomic_command"] = executed.group(1) if executed else "stop"
            return json.dumps({"counterfactuals": items})
        return json.dumps(answer)


class _Handler(http.server.BaseHTTPRequestHandler):
    protocol_version = "HTTP/1.1"
    state: FakeVLM

    def log_message(self, format: str, *args: Any) -> None:  # quiet
        return

    def _json(self, status: int, body: Any, headers: dict[str, str] | None = None) -> None:
        data = json.dumps(body).encode()
        self.send_response(status)
        self.send_header("Content-Type", "application/json")
        self.send_header("Content-Length", str(len(data)))
        for k, v in (headers or {}).items():
            self.send_header(k, v)
        self.end_headers()
        with contextlib.suppress(BrokenPipeError, ConnectionResetError):
            self.wfile.write(data)

    def _body(self) -> bytes:
        return self.rfile.read(int(self.headers.get("Content-Length", 0)))

    def _transport_fault(self, fault: str | None) -> bool:
        """Sends the fault's reply if it is an HTTP-level one; True when it did."""
        if fault == "429":
            self._json(429, {"error": {"message": "rate limited", "code": 429}}, {"Retry-After": "1"})
        elif fault == "500":
            self._json(500, {"error": {"message": "internal error", "code": 500}})
        elif fault == "timeout":
            time.sleep(self.state.sleep_s)
            self.close_connection = True
        elif fault == "drop":
            self.close_connection = True
        else:
            return False
        return True


class _OpenAIHandler(_Handler):
    def do_POST(self) -> None:
        body = json.loads(self._body())
        self.state.auth_headers.add(self.headers.get("Authorization", ""))
        if not self.path.endswith("/chat/completions"):
            return self._json(404, {"error": {"message": f"no route {self.path}"}})
        first = body["messages"][0]["content"]
        prompt = next(p["text"] for p in first if p["type"] == "text")
        images = [base64.b64decode(p["image_url"]["url"].split(",", 1)[1]) for p in first if p["type"] == "image_url"]
        key = wire_key(prompt, images)
        if key not in self.state.table:
            return self._json(400, {"error": {"message": "unknown request"}})
        if self.state.held():
            self.close_connection = True
            return None
        fault = self.state.next_fault(key)
        if self._transport_fault(fault):
            return None
        text = self.state.answer_text(key, prompt, fault)
        if fault is None:
            self.state.success(key)
        return self._json(200, {"choices": [{"message": {"role": "assistant", "content": text},
                                             "finish_reason": "stop"}],
                                "usage": {"prompt_tokens": len(prompt) // 4 + 258 * len(images),
                                          "completion_tokens": len(text) // 4}})


def _b64(data: str) -> bytes:
    """The SDK sends URL-safe base64, a JSONL batch file the standard alphabet."""
    return base64.urlsafe_b64decode(data.replace("+", "-").replace("/", "_"))


def _gemini_key(request: dict[str, Any]) -> tuple[str, str]:
    parts = request["contents"][0]["parts"]
    prompt = next(p["text"] for p in parts if "text" in p)
    images = [_b64((p.get("inlineData") or p["inline_data"])["data"]) for p in parts
              if "inlineData" in p or "inline_data" in p]
    return wire_key(prompt, images), prompt


def _gemini_response(text: str, prompt: str) -> dict[str, Any]:
    return {"candidates": [{"content": {"role": "model", "parts": [{"text": text}]}, "finishReason": "STOP"}],
            "usageMetadata": {"promptTokenCount": len(prompt) // 4 + 258, "candidatesTokenCount": len(text) // 4}}


class _GeminiHandler(_Handler):
    """generateContent, the resumable files upload, batchGenerateContent, batches.get and files download."""

    POLLS_BEFORE_DONE = 2  # batches.get says RUNNING this many times per job first

    def do_POST(self) -> None:
        state, body = self.state, self._body()
        if self.headers.get("X-Goog-Upload-Command", "").startswith("start"):
            with state.lock:
                upload = f"u{len(state.files)}"
                state.files[upload] = b""
            self.send_response(200)
            self.send_header("X-Goog-Upload-URL", f"http://127.0.0.1:{self.server.server_address[1]}/upload/{upload}")
            self.send_header("Content-Length", "0")
            self.end_headers()
            return None
        if self.path.startswith("/upload/"):
            upload = self.path.rsplit("/", 1)[1]
            state.files[upload] += body
            data = json.dumps({"file": {"name": f"files/{upload}", "state": "ACTIVE"}}).encode()
            self.send_response(200)
            self.send_header("X-Goog-Upload-Status", "final")
            self.send_header("Content-Length", str(len(data)))
            self.end_headers()
            self.wfile.write(data)
            return None
        if self.path.endswith(":generateContent"):
            key, prompt = _gemini_key(json.loads(body))
            if key not in state.table:
                return self._json(400, {"error": {"code": 400, "message": "unknown request", "status": "INVALID"}})
            fault = state.next_fault(key)
            if self._transport_fault(fault):
                return None
            text = state.answer_text(key, prompt, fault)
            if fault is None:
                state.success(key)
            return self._json(200, _gemini_response(text, prompt))
        if self.path.endswith(":batchGenerateContent"):
            source = json.loads(body)["batch"]["inputConfig"]["fileName"].split("/", 1)[1]
            lines = []
            for line in state.files[source].decode().splitlines():
                record = json.loads(line)
                key, prompt = _gemini_key(record["request"])
                fault = state.next_fault(key)
                if fault in ("429", "500", "timeout", "drop"):
                    lines.append({"key": record["key"], "error": {"code": 500, "message": f"injected {fault}"}})
                    continue
                text = state.answer_text(key, prompt, fault)
                if fault is None:
                    state.success(key)
                lines.append({"key": record["key"], "response": _gemini_response(text, prompt)})
            with state.lock:
                state.batch_jobs_created += 1
                job = f"job{state.batch_jobs_created}"
                state.files[f"out-{job}"] = "".join(json.dumps(line) + "\n" for line in lines).encode()
                state.polls[job] = 0
                state.display_names[job] = json.loads(body)["batch"].get("displayName", "")
                lose = state.lost_create_replies > 0
                state.lost_create_replies -= lose
            if lose:
                self.close_connection = True
                return None
            return self._json(200, {"name": f"batches/{job}", "metadata": {"name": f"batches/{job}",
                                                                            "state": "BATCH_STATE_PENDING"}})
        return self._json(404, {"error": {"code": 404, "message": f"no route {self.path}"}})

    def do_GET(self) -> None:
        state = self.state
        if self.path.split("?", 1)[0].endswith("/batches"):  # batches.list, one page
            with state.lock:
                jobs = [{"name": f"batches/{job}", "metadata": {"name": f"batches/{job}", "displayName": display,
                                                                "state": "BATCH_STATE_RUNNING"}}
                        for job, display in state.display_names.items()]
            return self._json(200, {"operations": jobs})
        if "/batches/" in self.path:
            job = self.path.rsplit("/", 1)[1]
            with state.lock:
                state.polls[job] += 1
                done = state.polls[job] > self.POLLS_BEFORE_DONE
            metadata = {"name": f"batches/{job}", "state": "BATCH_STATE_SUCCEEDED" if done else "BATCH_STATE_RUNNING"}
            if done:
                metadata["output"] = {"responsesFile": f"files/out-{job}"}
            return self._json(200, {"name": f"batches/{job}", "metadata": metadata, "done": done})
        if ":download" in self.path:
            data = state.files[self.path.split("/files/", 1)[1].split(":", 1)[0]]
            self.send_response(200)
            self.send_header("Content-Length", str(len(data)))
            self.end_headers()
            self.wfile.write(data)
            return None
        return self._json(404, {"error": {"code": 404, "message": f"no route {self.path}"}})


@contextlib.contextmanager
def serve(handler: type[_Handler], state: FakeVLM) -> Iterator[str]:
    """Runs the server in a thread; yields its base URL."""
    cls = type(handler.__name__, (handler,), {"state": state})
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), cls)
    server.daemon_threads = True
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        yield f"http://127.0.0.1:{server.server_address[1]}"
    finally:
        server.shutdown()
        server.server_close()


def openai_server(state: FakeVLM) -> contextlib.AbstractContextManager[str]:
    return serve(_OpenAIHandler, state)


def gemini_server(state: FakeVLM) -> contextlib.AbstractContextManager[str]:
    return serve(_GeminiHandler, state)


def grep(folder: Path, secret: str) -> list[str]:
    """Files under `folder` whose bytes contain `secret`."""
    return [str(p) for p in folder.rglob("*") if p.is_file() and secret.encode() in p.read_bytes()]
