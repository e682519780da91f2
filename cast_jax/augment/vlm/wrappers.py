"""Backend wrappers for cross-cutting concerns: answer validation and a spending guard.

Wrappers are backends themselves and keep the inner backend's `name` (they do not change answers),
so they stack: `CachedBackend(BudgetBackend(ValidatingBackend(network_backend), max_requests=...), store)`
validates every fresh answer (where a retry wrapper can see the failure) and charges only cache misses.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from cast_jax.atomic_commands import ATOMIC_COMMANDS
from cast_jax.augment.vlm.base import (
    COUNTERFACTUAL,
    MANIP_COUNTERFACTUAL,
    AnswerError,
    VLMBackend,
    VLMRequest,
    VLMResponse,
    check_responses,
)
from cast_jax.augment.vlm.schema import SchemaViolation, validate
from cast_jax.errors import InputError


class BudgetExceeded(InputError, RuntimeError):
    """A batch would go past the request or cost limit set for this run; nothing of it was sent."""


def semantic_problem(request: VLMRequest, answer: Any) -> str | None:
    """What makes a schema-valid answer unusable for its stage, or None. Counterfactual: every command in
    the enum, none the executed one (`ref["executed"]`, read here and never sent) and none repeated.
    Manipulation counterfactuals: no subtask the executed one, no task repeated or one of the original
    instructions (`ref["instructions"]`)."""
    if request.stage == MANIP_COUNTERFACTUAL:
        return _manip_problem(request, answer)
    if request.stage != COUNTERFACTUAL:
        return None
    executed, seen = request.ref.get("executed"), set()
    for i, item in enumerate(answer["counterfactuals"]):
        command = item["atomic_command"]
        if command not in ATOMIC_COMMANDS:
            return f"counterfactuals[{i}].atomic_command {command!r} is not one of {', '.join(ATOMIC_COMMANDS)}"
        if command == executed:
            return f"counterfactuals[{i}].atomic_command is {command!r}, the command the robot executed"
        if command in seen:
            return f"counterfactuals[{i}].atomic_command {command!r} repeats an earlier one"
        seen.add(command)
    return None


def _manip_problem(request: VLMRequest, answer: Any) -> str | None:
    executed = request.ref.get("executed")
    seen = {" ".join(str(t).lower().split()) for t in request.ref.get("instructions", ())}
    for i, item in enumerate(answer["counterfactuals"]):
        if item["subtask"] == executed:
            return f"counterfactuals[{i}].subtask is {executed!r}, the subtask the robot executed"
        task = " ".join(item["task"].lower().split())
        if task in seen:
            return f"counterfactuals[{i}].task {item['task']!r} repeats an original instruction or an earlier task"
        seen.add(task)
    return None


def validate_response(request: VLMRequest, response: VLMResponse) -> None:
    """Raise AnswerError unless `response` answers `request` and fits its schema."""
    if response.request_id != request.id:
        raise AnswerError(request.id, request.stage, response.backend, "$",
                          f"an answer for another request ({response.request_id})")
    try:
        validate(response.answer, request.schema)
    except SchemaViolation as e:
        raise AnswerError(request.id, request.stage, response.backend, e.path, e.problem) from None


class ValidatingBackend:
    """Checks every answer of `backend` against its request's schema (AnswerError) and id (BackendError)."""

    def __init__(self, backend: VLMBackend) -> None:
        self.backend = backend

    @property
    def name(self) -> str:
        return self.backend.name

    def answer(self, requests: Sequence[VLMRequest]) -> list[VLMResponse]:
        responses = self.backend.answer(requests)
        check_responses(requests, responses, self.name)
        for request, response in zip(requests, responses, strict=True):
            validate_response(request, response)
        return responses


class BudgetBackend:
    """Refuses, before sending, any batch that would pass `max_requests` or follow spending `max_cost_usd`.

    Costs are known only after an answer (`VLMResponse.cost_usd`; None counts as unknown, see
    `unpriced`), so the cost limit stops the first batch sent after the spend reached it.
    """

    def __init__(self, backend: VLMBackend, max_requests: int | None = None,
                 max_cost_usd: float | None = None) -> None:
        if max_requests is not None and max_requests < 0:
            raise ValueError(f"max_requests must be >= 0, got {max_requests}")
        if max_cost_usd is not None and max_cost_usd < 0:
            raise ValueError(f"max_cost_usd must be >= 0, got {max_cost_usd}")
        self.backend, self.max_requests, self.max_cost_usd = backend, max_requests, max_cost_usd
        self.requests_sent = 0
        self.cost_usd = 0.0
        self.unpriced = 0  # answers without a cost

    @property
    def name(self) -> str:
        return self.backend.name

    def answer(self, requests: Sequence[VLMRequest]) -> list[VLMResponse]:
        if self.max_requests is not None and self.requests_sent + len(requests) > self.max_requests:
            raise BudgetExceeded(
                f"{self.name}: sending {len(requests)} more requests would pass the limit of "
                f"{self.max_requests} ({self.requests_sent} sent)"
            )
        if self.max_cost_usd is not None and self.cost_usd >= self.max_cost_usd:
            raise BudgetExceeded(
                f"{self.name}: spent ${self.cost_usd:.2f} of the ${self.max_cost_usd:.2f} limit"
            )
        responses = self.backend.answer(requests)
        self.requests_sent += len(requests)
        for response in responses:
            if response.cost_usd is None:
                self.unpriced += 1
            else:
                self.cost_usd += response.cost_usd
        return responses
