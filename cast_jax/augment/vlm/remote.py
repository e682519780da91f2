"""The engine every network backend shares: one provider `Client` wrapped in bounded concurrency, rate limits,
retries, validation with re-asking, and the cost guard.

Per request: reserve its estimated cost with the guard (BudgetExceeded stops the stage before sending),
wait for the rate limits, send with retries (cast_jax.augment.vlm.transport), parse the JSON, check the
schema and the stage's semantics (wrappers.semantic_problem); an invalid answer is asked again, the
previous answer and what is wrong with it added to the conversation, up to `max_reasks` times. Each answer
is handed to `on_answer` as it arrives (CachedBackend stores it at once); a request whose retries or re-asks
run out is handed to `on_failure` with its reason. The provider's usage is summed over a request's asks.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import random
import threading
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import Any, Protocol

from tqdm import tqdm

from cast_jax.augment.vlm.base import OnAnswer, OnFailure, RequestsFailed, VLMRequest, VLMResponse
from cast_jax.augment.vlm.limits import RateLimiter
from cast_jax.augment.vlm.pricing import CostGuard, Estimator, Price
from cast_jax.augment.vlm.schema import SchemaViolation, validate
from cast_jax.augment.vlm.secrets import redact
from cast_jax.augment.vlm.transport import RequestFailed, RetryPolicy, with_retries
from cast_jax.augment.vlm.wrappers import BudgetExceeded, semantic_problem

log = logging.getLogger(__name__)


@dataclasses.dataclass(frozen=True)
class Reply:
    """A provider's answer text and the usage it reported (None where it reported none)."""

    text: str
    input_tokens: int | None = None
    output_tokens: int | None = None


# (previous answer text, what is wrong with it), oldest first: the conversation of a re-ask.
Corrections = Sequence[tuple[str, str]]


class Client(Protocol):
    """Sends one request to one provider; raises transport.TransientError / PermanentError."""

    provider: str  # "openai" or "gemini": the image-token rule of pricing.image_tokens

    def send(self, request: VLMRequest, corrections: Corrections) -> Reply: ...


def correction_text(problem: str) -> str:
    """The user turn that re-asks after an invalid answer."""
    return (f"That answer is invalid: {problem}. Answer the same request again with one JSON object that fits "
            "the response schema and every rule of the request.")


def parse_answer(request: VLMRequest, text: str) -> tuple[Any, str | None]:
    """(answer, None) for a usable answer, else (None, what is wrong)."""
    body = text.strip()
    if body.startswith("```"):  # some models fence JSON even in JSON mode
        body = body.strip("`").removeprefix("json").strip()
    try:
        answer = json.loads(body)
    except json.JSONDecodeError as e:
        return None, f"it is not valid JSON ({e.msg} at character {e.pos})"
    try:
        validate(answer, request.schema)
    except SchemaViolation as e:
        return None, f"{e.problem} at {e.path}"
    problem = semantic_problem(request, answer)
    return (None, problem) if problem else (answer, None)


class RemoteBackend:
    """A `StreamingBackend` over `client` (module docstring). `name` identifies the model and endpoint, never
    a key: it is written into the answer store."""

    def __init__(self, client: Client, name: str, price: Price, guard: CostGuard, limiter: RateLimiter,
                 retry: RetryPolicy, concurrency: int = 4, max_reasks: int = 2, progress: bool = False,
                 seed: int = 0) -> None:
        if concurrency < 1:
            raise ValueError(f"concurrency must be >= 1, got {concurrency}")
        self.client, self._name, self.price, self.guard, self.limiter = client, name, price, guard, limiter
        self.retry, self.concurrency, self.max_reasks, self.progress = retry, concurrency, max_reasks, progress
        self.estimate = Estimator(client.provider, price)
        self._rng, self._lock = random.Random(seed), threading.Lock()
        self.input_tokens = self.output_tokens = 0

    @property
    def name(self) -> str:
        return self._name

    def answer(self, requests: Sequence[VLMRequest]) -> list[VLMResponse]:
        answers: dict[str, VLMResponse] = {}
        failures: list[str] = []
        self.answer_each(requests, lambda r, a: answers.__setitem__(r.id, a),
                         lambda r, kind, reason, n: failures.append(f"{r.stage} {r.id[:12]}: {kind}, {reason}"))
        if failures:
            raise RequestsFailed(f"{len(failures)} requests to {self.name} have no answer: " + "; ".join(failures[:3]))
        return [answers[r.id] for r in requests]

    def answer_each(self, requests: Sequence[VLMRequest], on_answer: OnAnswer, on_failure: OnFailure) -> None:
        stop: list[BudgetExceeded] = []
        stage = requests[0].stage if requests else ""
        bar = tqdm(total=len(requests), desc=f"{stage} ({self.name})", disable=not self.progress, leave=False)

        def one(request: VLMRequest) -> None:
            if stop:
                return
            try:
                self._one(request, on_answer, on_failure)
            except BudgetExceeded as e:
                stop.append(e)
            with self._lock:
                bar.update(1)
                bar.set_postfix_str(f"${self.guard.spent:.4f}")

        try:
            with ThreadPoolExecutor(self.concurrency, thread_name_prefix="vlm") as pool:
                for future in [pool.submit(one, r) for r in requests]:
                    future.result()
        finally:
            bar.close()
        if stop:
            raise stop[0]

    def _one(self, request: VLMRequest, on_answer: OnAnswer, on_failure: OnFailure) -> None:
        corrections: list[tuple[str, str]] = []
        tokens_in = tokens_out = tries = 0
        cost: float | None = 0.0
        for _ in range(self.max_reasks + 1):
            extra = sum(len(text) + len(correction_text(problem)) for text, problem in corrections)
            estimate = self.estimate(request, extra)
            self.guard.reserve(estimate.cost_usd, f"{request.stage} request {request.id[:12]}")

            def send(estimate_tokens: int = estimate.input_tokens + estimate.output_tokens) -> Reply:
                self.limiter.acquire(estimate_tokens)
                return self.client.send(request, corrections)

            try:
                reply, n = with_retries(send, self.retry, self._random())
            except RequestFailed as e:
                self.guard.settle(estimate.cost_usd, 0.0)  # a refused or failed call is not billed
                reason = redact(e.reason)
                log.warning("%s request %s failed: %s", request.stage, request.id[:12], reason)
                with self._lock:
                    on_failure(request, "failed", reason, tries + self.retry.max_attempts)
                return
            tries += n
            known = reply.input_tokens is not None and reply.output_tokens is not None
            actual = self.price.cost(reply.input_tokens or 0, reply.output_tokens or 0) if known else None
            self.guard.settle(estimate.cost_usd, actual)
            tokens_in += reply.input_tokens or 0
            tokens_out += reply.output_tokens or 0
            cost = None if cost is None or actual is None else cost + actual
            with self._lock:
                self.input_tokens += reply.input_tokens or 0
                self.output_tokens += reply.output_tokens or 0
            answer, problem = parse_answer(request, reply.text)
            if problem is None:
                response = VLMResponse(request.id, answer, reply.text, self.name, tokens_in, tokens_out, cost,
                                       meta={"asks": len(corrections) + 1, "tries": tries})
                with self._lock:
                    on_answer(request, response)
                return
            corrections.append((reply.text, redact(problem)))
        with self._lock:
            on_failure(request, "rejected", f"{len(corrections)} invalid answers; the last: {corrections[-1][1]}",
                       tries)

    def _random(self) -> random.Random:
        with self._lock:
            return random.Random(self._rng.random())
