"""VLM requests, responses and the backend protocol: what every stage and backend agrees on.

A `VLMRequest` is immutable and content-addressed: its `id` (sha256 of a canonical JSON of stage,
prompt version, prompt text, image digests, response schema and `ref`) joins an answer to its request
and keys the answer store. Answers are never matched by text the model echoes back.

`ref` is privileged context a real VLM never sees (the trajectory folder, frame indices, the executed
command): oracle backends answer from it, and it keeps two rows with the same prompt and images apart.
Give the trajectory relative to the data root (`OracleBackend(root=...)`), so that moving the data
keeps every id, and with it every paid-for answer in the store.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import re
import types
from collections.abc import Callable, Mapping, Sequence
from typing import Any, Protocol, runtime_checkable

from cast_jax.augment.vlm.schema import check_schema
from cast_jax.errors import InputError

DESCRIBE = "describe"
SUMMARIZE = "summarize"
FILTER = "filter"
COUNTERFACTUAL = "counterfactual"
STAGES: tuple[str, ...] = (DESCRIBE, SUMMARIZE, FILTER, COUNTERFACTUAL)
# Manipulation asks one question: counterfactual tasks at a subtask boundary (the data already has its task labels).
MANIP_COUNTERFACTUAL = "manip_counterfactual"
MANIP_STAGES: tuple[str, ...] = (MANIP_COUNTERFACTUAL,)

# Part of every id: changing how ids are computed must change every id, not collide with old ones.
REQUEST_FORMAT = "cast_jax.vlm.request/1"
# Stage names become store file names.
STAGE_NAME = re.compile(r"[a-z][a-z0-9_]*")
_IMAGE_MAGIC: dict[bytes, str] = {b"\xff\xd8\xff": "image/jpeg", b"\x89PNG\r\n\x1a\n": "image/png"}


class BackendError(RuntimeError):
    """A backend broke the protocol (answers missing, extra, or for other requests): a bug, not an input."""


class RequestsFailed(InputError, RuntimeError):
    """Requests left without an answer after their retries; recorded in the answer store, asked again next run."""


class AnswerError(InputError, ValueError):
    """An answer does not fit its request's response schema; names the request id and the field."""

    def __init__(self, request_id: str, stage: str, backend: str, path: str, problem: str) -> None:
        super().__init__(f"{backend} answered {stage} request {request_id} with {problem} at {path}")
        self.request_id, self.path = request_id, path


def image_mime_type(data: bytes) -> str:
    """"image/jpeg" or "image/png" from the file signature; ValueError for anything else."""
    for magic, mime in _IMAGE_MAGIC.items():
        if data.startswith(magic):
            return mime
    raise ValueError(f"image is neither JPEG nor PNG (starts with {data[:8]!r})")


def freeze_json(value: Any, path: str = "$") -> Any:
    """A read-only deep copy of a JSON value: mappings -> MappingProxyType, sequences -> tuples.

    Raises TypeError naming the path of anything that is not JSON (keys must be str, floats finite).
    """
    if isinstance(value, Mapping):
        if not all(isinstance(k, str) for k in value):
            raise TypeError(f"{path}: JSON object keys must be strings, got {list(value)!r}")
        return types.MappingProxyType({str(k): freeze_json(v, f"{path}.{k}") for k, v in value.items()})
    if isinstance(value, list | tuple):
        return tuple(freeze_json(v, f"{path}[{i}]") for i, v in enumerate(value))
    if value is None or isinstance(value, bool):
        return value
    if isinstance(value, str):
        return str(value)  # a StrEnum member becomes its plain value
    if isinstance(value, int):
        return int(value)
    if isinstance(value, float):
        if not math.isfinite(value):
            raise TypeError(f"{path}: {value} is not a JSON number")
        return value
    raise TypeError(f"{path}: {type(value).__name__} is not JSON")


def thaw_json(value: Any) -> Any:
    """Plain dicts and lists from `freeze_json`'s output (for json.dumps and for mutable copies)."""
    if isinstance(value, Mapping):
        return {k: thaw_json(v) for k, v in value.items()}
    if isinstance(value, tuple | list):
        return [thaw_json(v) for v in value]
    return value


def canonical_json(value: Any) -> str:
    """One spelling per JSON value: sorted keys, no whitespace, UTF-8 text."""
    return json.dumps(thaw_json(value), sort_keys=True, separators=(",", ":"), ensure_ascii=False,
                      allow_nan=False)


@dataclasses.dataclass(frozen=True, eq=False)
class VLMRequest:
    """One question to a VLM; equal (and hashed) by `id`.

    Args:
        stage: the pipeline stage ("describe", ...); lowercase, also the answer store's file name.
        prompt_version: the stage prompt's version (cast_jax.augment.prompts).
        prompt: the full prompt text.
        images: encoded JPEG or PNG files, in the order the prompt refers to them.
        schema: the JSON schema the answer must satisfy (the subset in cast_jax.augment.vlm.schema).
        ref: JSON-serializable privileged context for oracle backends (see the module docstring).
    `schema` and `ref` are stored as read-only deep copies, so the id cannot drift from the content.
    """

    stage: str
    prompt_version: str
    prompt: str
    images: tuple[bytes, ...]
    schema: Mapping[str, Any]
    ref: Mapping[str, Any]
    id: str = dataclasses.field(init=False)
    # The identity of what a VLM is shown (the id less `ref`): requests equal in it get one paid answer.
    wire_id: str = dataclasses.field(init=False, repr=False)

    def __post_init__(self) -> None:
        if not STAGE_NAME.fullmatch(self.stage):
            raise ValueError(f"stage must match {STAGE_NAME.pattern}, got {self.stage!r}")
        images = tuple(self.images)
        for i, image in enumerate(images):
            if not isinstance(image, bytes):
                raise TypeError(f"image {i} must be encoded bytes, got {type(image).__name__}")
            image_mime_type(image)
        schema = freeze_json(self.schema)
        check_schema(schema)
        ref = freeze_json(self.ref)
        if not isinstance(ref, Mapping):
            raise TypeError(f"ref must be a JSON object, got {type(self.ref).__name__}")
        identity = {
            "format": REQUEST_FORMAT, "stage": self.stage, "prompt_version": self.prompt_version,
            "prompt": self.prompt, "images": [hashlib.sha256(b).hexdigest() for b in images],
            "schema": schema, "ref": ref,
        }
        object.__setattr__(self, "images", images)
        object.__setattr__(self, "schema", schema)
        object.__setattr__(self, "ref", ref)
        object.__setattr__(self, "id", hashlib.sha256(canonical_json(identity).encode()).hexdigest())
        del identity["ref"]
        object.__setattr__(self, "wire_id", hashlib.sha256(canonical_json(identity).encode()).hexdigest())

    def __eq__(self, other: object) -> bool:
        return isinstance(other, VLMRequest) and other.id == self.id

    def __hash__(self) -> int:
        return hash(self.id)

    def __repr__(self) -> str:
        return f"VLMRequest(stage={self.stage!r}, id={self.id[:12]}..., images={len(self.images)})"

    def __reduce__(self) -> tuple[type[VLMRequest], tuple[Any, ...]]:
        # MappingProxyType does not pickle; rebuilding from plain copies also recomputes (checks) the id.
        return (VLMRequest, (self.stage, self.prompt_version, self.prompt, self.images,
                             thaw_json(self.schema), thaw_json(self.ref)))


@dataclasses.dataclass(frozen=True)
class VLMResponse:
    """One answer. `answer` is the parsed JSON, `raw` the text it was parsed from.

    Token and cost counts are None where the backend does not know them. `meta` is backend-specific
    JSON kept in the store with the answer (oracle backends record there which labels are correct).
    Treat `answer` and `meta` as read-only.
    """

    request_id: str
    answer: Any
    raw: str
    backend: str
    input_tokens: int | None = None
    output_tokens: int | None = None
    cost_usd: float | None = None
    meta: Mapping[str, Any] = dataclasses.field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_json(cls, data: Mapping[str, Any]) -> VLMResponse:
        return cls(**data)


@runtime_checkable
class VLMBackend(Protocol):
    """Answers batches of requests.

    `answer` returns one response per request, in request order, each carrying its request's id;
    callers check that (`check_responses`). Cross-cutting concerns (caching, validation, budgets,
    retries, rate limits) are wrappers around this protocol, not parts of each backend. `name` names
    what produces the answers (model and settings included): a store holds one backend's answers.
    """

    @property
    def name(self) -> str: ...

    def answer(self, requests: Sequence[VLMRequest]) -> list[VLMResponse]: ...


# on_answer(request, response) / on_failure(request, kind "failed" | "rejected", reason, attempts)
OnAnswer = Callable[[VLMRequest, VLMResponse], None]
OnFailure = Callable[[VLMRequest, str, str, int], None]


@runtime_checkable
class StreamingBackend(Protocol):
    """A backend that reports each answer (or failure) as it arrives, so it is stored at once: a killed run
    loses only the requests in flight. `answer_each` returns when every request is reported, or raises
    (BudgetExceeded) after reporting those that finished."""

    @property
    def name(self) -> str: ...

    def answer_each(self, requests: Sequence[VLMRequest], on_answer: OnAnswer, on_failure: OnFailure) -> None: ...


def check_responses(requests: Sequence[VLMRequest], responses: Sequence[VLMResponse], backend: str) -> None:
    """Raise BackendError unless `responses` answer `requests` one to one, in order, by id."""
    if len(responses) != len(requests):
        raise BackendError(f"backend {backend} returned {len(responses)} answers for {len(requests)} requests")
    for i, (request, response) in enumerate(zip(requests, responses, strict=True)):
        if response.request_id != request.id:
            raise BackendError(
                f"backend {backend}: answer {i} is for request {response.request_id}, "
                f"but request {i} is {request.stage} {request.id}"
            )
