"""Backend `gemini` through the `google-genai` package (the `vlm` extra): online requests, or the Batch API.

Online (`GeminiClient`, driven by remote.RemoteBackend): one generateContent call per request, images inline,
the stage's schema as the JSON response schema. Batch (`GeminiBatchBackend`): the requests are written as a
JSONL file, uploaded, submitted as one batch job, polled, and its results file read back. Each job's request
ids and display name are saved in `<out>/vlm_answers/gemini_batch_jobs.json` before it is created and its
name once it is, so a restarted run polls the same job instead of paying for a new one (and a create whose
reply was lost is found by its display name rather than repeated). Invalid answers go to a follow-up job
with their corrections.
Keys: GEMINI_API_KEY or GOOGLE_API_KEY (or vlm.api_key_file), or Vertex AI with vlm.vertex_project.
"""

from __future__ import annotations

import base64
import hashlib
import importlib
import json
import logging
import os
import random
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from cast_jax.augment.vlm.base import OnAnswer, OnFailure, VLMRequest, VLMResponse, image_mime_type, thaw_json
from cast_jax.augment.vlm.pricing import CostGuard, Estimator, Price
from cast_jax.augment.vlm.remote import Corrections, Reply, correction_text, parse_answer
from cast_jax.augment.vlm.secrets import api_key, redact
from cast_jax.augment.vlm.transport import RetryPolicy, TransientError, parse_retry_after, status_error, with_retries
from cast_jax.augment.vlm.wrappers import BudgetExceeded
from cast_jax.errors import ConfigError

log = logging.getLogger(__name__)
KEY_ENV = ("GEMINI_API_KEY", "GOOGLE_API_KEY")
JOBS_FILE = "gemini_batch_jobs.json"
DONE_STATES = ("JOB_STATE_SUCCEEDED", "JOB_STATE_FAILED", "JOB_STATE_CANCELLED", "JOB_STATE_EXPIRED")


def client(base_url: str, api_key_file: str, vertex_project: str, vertex_location: str, timeout_s: float) -> Any:
    """A genai.Client with its own retries off (ours are the ones that count)."""
    try:
        from google import genai
        from google.genai import types
    except ImportError:
        raise ConfigError("--config.vlm.backend=gemini needs the google-genai package (the vlm extra): "
                          "pip install -e '.[vlm]'") from None
    http = types.HttpOptions(base_url=base_url or None, timeout=int(timeout_s * 1000),
                             retry_options=types.HttpRetryOptions(attempts=1))
    if vertex_project:
        return genai.Client(vertexai=True, project=vertex_project, location=vertex_location, http_options=http)
    return genai.Client(api_key=api_key(KEY_ENV, api_key_file, what="--config.vlm.backend=gemini"), http_options=http)


def contents(request: VLMRequest, corrections: Corrections) -> list[dict[str, Any]]:
    """The conversation in the REST API's JSON (images base64, `ref` never included)."""
    parts: list[dict[str, Any]] = [{"text": request.prompt}]
    parts += [{"inlineData": {"mimeType": image_mime_type(i), "data": base64.b64encode(i).decode()}}
              for i in request.images]
    out = [{"role": "user", "parts": parts}]
    for text, problem in corrections:
        out += [{"role": "model", "parts": [{"text": text}]},
                {"role": "user", "parts": [{"text": correction_text(problem)}]}]
    return out


def generation_config(request: VLMRequest) -> dict[str, Any]:
    return {"responseMimeType": "application/json", "responseJsonSchema": thaw_json(request.schema)}


def _transport_errors() -> tuple[type[BaseException], ...]:
    """The HTTP library's connection and timeout errors (genai uses httpx, or its successor httpx2)."""
    found: list[type[BaseException]] = [TimeoutError, ConnectionError]
    for name in ("httpx2", "httpx"):
        try:
            found.append(importlib.import_module(name).TransportError)
        except (ImportError, AttributeError):
            continue
    return tuple(found)


def _call(fn: Any, *args: Any, **kwargs: Any) -> Any:
    """`fn(...)` with the SDK's errors turned into transport.TransientError / PermanentError."""
    from google.genai import errors

    try:
        return fn(*args, **kwargs)
    except errors.APIError as e:
        headers = getattr(getattr(e, "response", None), "headers", None) or {}
        raise status_error(int(e.code or 500), redact(str(e.message or e)),
                           parse_retry_after(headers.get("retry-after"))) from None
    except _transport_errors() as e:
        raise TransientError(redact(f"connection failed or timed out: {type(e).__name__}: {e}")) from None


class GeminiClient:
    """One generateContent call per request (remote.Client)."""

    provider = "gemini"

    def __init__(self, genai_client: Any, model: str, timeout_s: float) -> None:
        self.client, self.model, self.timeout_s = genai_client, model, timeout_s

    def send(self, request: VLMRequest, corrections: Corrections) -> Reply:
        config = {"response_mime_type": "application/json", "response_json_schema": thaw_json(request.schema)}
        response = _call(self.client.models.generate_content, model=self.model,
                         contents=contents(request, corrections), config=config)
        usage = response.usage_metadata
        output = None if usage is None else (usage.candidates_token_count or 0) + (usage.thoughts_token_count or 0)
        return Reply(response.text or "", None if usage is None else usage.prompt_token_count, output)


class GeminiBatchBackend:
    """The Batch API as a StreamingBackend (module docstring); one job per batch of vlm.batch_size requests."""

    def __init__(self, genai_client: Any, model: str, price: Price, guard: CostGuard, jobs_file: Path,
                 poll_s: float, max_reasks: int, retry: RetryPolicy, progress: bool = False) -> None:
        self.client, self.model, self.price, self.guard, self.jobs_file = genai_client, model, price, guard, jobs_file
        self.poll_s, self.max_reasks, self.retry, self.progress = poll_s, max_reasks, retry, progress
        self.estimate = Estimator("gemini", price)
        self._rng = random.Random(0)

    @property
    def name(self) -> str:
        return f"gemini-batch/{self.model}"

    # -- the jobs file -------------------------------------------------------------------------

    def _jobs(self) -> dict[str, dict[str, Any]]:
        return json.loads(self.jobs_file.read_text()) if self.jobs_file.exists() else {}

    def _save(self, jobs: dict[str, dict[str, Any]]) -> None:
        tmp = self.jobs_file.with_suffix(".tmp")
        with tmp.open("w") as f:
            json.dump(jobs, f, indent=1, sort_keys=True)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, self.jobs_file)

    def _api(self, fn: Any, *args: Any, **kwargs: Any) -> Any:
        return with_retries(lambda: _call(fn, *args, **kwargs), self.retry, self._rng)[0]

    # -- one job -------------------------------------------------------------------------------

    def _find(self, display_name: str) -> str | None:
        """The name of the job created under `display_name`, if the service has one."""
        for job in self._api(lambda: list(self.client.batches.list())):
            if job.display_name == display_name:
                return str(job.name)
        return None

    def _submit(self, requests: Sequence[VLMRequest], corrections: dict[str, list[tuple[str, str]]],
                display_name: str) -> str:
        """Uploads the requests and creates their job, unless the service already has one by `display_name`
        (a create whose reply was lost, or a run killed before saving the job's name): one job, paid once."""
        if (found := self._find(display_name)) is not None:
            return found
        lines = [json.dumps({"key": r.id, "request": {"contents": contents(r, corrections.get(r.id, [])),
                                                      "generationConfig": generation_config(r)}})
                 for r in requests]
        with tempfile.NamedTemporaryFile("w", suffix=".jsonl", delete=False) as f:
            f.write("\n".join(lines) + "\n")
        try:
            uploaded = self._api(self.client.files.upload, file=f.name,
                                 config={"mime_type": "jsonl", "display_name": display_name})
        finally:
            os.unlink(f.name)

        def create() -> Any:
            if (found := self._find(display_name)) is not None:  # an earlier try's create went through
                return found
            return str(_call(self.client.batches.create, model=self.model, src=uploaded.name,
                             config={"display_name": display_name}).name)

        return with_retries(create, self.retry, self._rng)[0]

    def _results(self, name: str) -> dict[str, dict[str, Any]]:
        """Polls job `name` to its end; its result lines by key ({} for a job that failed as a whole)."""
        while True:
            job = self._api(self.client.batches.get, name=name)
            state = getattr(job.state, "name", str(job.state))
            if state in DONE_STATES:
                break
            time.sleep(self.poll_s)
        if state != "JOB_STATE_SUCCEEDED" or job.dest is None or not job.dest.file_name:
            log.warning("batch job %s ended %s", name, state)
            return {}
        data = self._api(self.client.files.download, file=job.dest.file_name)
        results = {}
        for line in data.decode().splitlines():
            if line.strip():
                record = json.loads(line)
                results[record["key"]] = record
        return results

    # -- StreamingBackend ----------------------------------------------------------------------

    def answer_each(self, requests: Sequence[VLMRequest], on_answer: OnAnswer, on_failure: OnFailure) -> None:
        pending = {r.id: r for r in requests}
        corrections: dict[str, list[tuple[str, str]]] = {}
        errors: dict[str, str] = {}
        stop: BudgetExceeded | None = None
        for _ in range(self.max_reasks + 1):
            if not pending or stop is not None:
                break
            jobs = self._jobs()
            for display_name, job in jobs.items():  # submitted by a run that stopped before saving the job's name
                if job["name"] is None and not job["done"] and set(job["ids"]) & pending.keys():
                    job["name"] = self._find(display_name)
                    if job["name"] is None:  # never created: submit its requests again below
                        job["done"] = True
            self._save(jobs)
            names = [d for d, j in jobs.items() if not j["done"] and set(j["ids"]) & pending.keys()]
            covered = {i for d in names for i in jobs[d]["ids"]}
            fresh, estimates = [], {}
            for request in (r for i, r in pending.items() if i not in covered):
                extra = sum(len(t) + len(correction_text(p)) for t, p in corrections.get(request.id, []))
                cost = self.estimate(request, extra).cost_usd
                try:
                    self.guard.reserve(cost, f"{request.stage} request {request.id[:12]}")
                except BudgetExceeded as e:
                    stop = e
                    break
                fresh.append(request)
                estimates[request.id] = cost
            if fresh:
                # Saved before the job exists, under a name fixed by its requests and this job's place in the
                # file: a restart finds the job by it (`_find`) whenever the create went through.
                display_name = f"cast-{fresh[0].stage}-{len(jobs)}-" + hashlib.sha256(
                    "".join(r.id for r in fresh).encode()).hexdigest()[:16]
                jobs[display_name] = {"ids": [r.id for r in fresh], "done": False, "name": None}
                self._save(jobs)
                jobs[display_name]["name"] = self._submit(fresh, corrections, display_name)
                self._save(jobs)  # before polling
                names.append(display_name)
            for display_name in names:
                name = jobs[display_name]["name"]
                for key, record in self._results(name).items():
                    if key in pending:
                        self._take(pending, key, record, estimates.pop(key, 0.0), corrections, errors, on_answer)
                for key in jobs[display_name]["ids"]:
                    if key in estimates:  # in the job, no result line
                        self.guard.settle(estimates.pop(key), 0.0)
                        errors.setdefault(key, f"batch job {name} returned no result")
                jobs = self._jobs()
                jobs[display_name]["done"] = True
                self._save(jobs)
        for key, request in pending.items():
            if key in errors or key in corrections:
                asks = corrections.get(key, [])
                reason = errors.get(key) or f"{len(asks)} invalid answers; the last: {asks[-1][1]}"
                on_failure(request, "failed" if key in errors else "rejected", reason, len(asks))
        if stop is not None:
            raise stop

    def _take(self, pending: dict[str, VLMRequest], key: str, record: dict[str, Any], estimate: float,
              corrections: dict[str, list[tuple[str, str]]], errors: dict[str, str], on_answer: OnAnswer) -> None:
        request = pending[key]
        if "error" in record:
            self.guard.settle(estimate, 0.0)
            errors[key] = redact(f"batch result error: {json.dumps(record['error'])[:300]}")
            return
        errors.pop(key, None)
        response = record.get("response", {})
        usage = response.get("usageMetadata", {})
        tokens_in = usage.get("promptTokenCount")
        tokens_out = None if tokens_in is None else usage.get("candidatesTokenCount", 0) + usage.get(
            "thoughtsTokenCount", 0)
        cost = None if tokens_in is None else self.price.cost(tokens_in, tokens_out or 0)
        self.guard.settle(estimate, cost)
        try:
            text = "".join(p.get("text", "") for p in response["candidates"][0]["content"]["parts"])
        except (KeyError, IndexError, TypeError):
            text = ""
        answer, problem = parse_answer(request, text)
        if problem is None:
            on_answer(request, VLMResponse(key, answer, text, self.name, tokens_in, tokens_out, cost,
                                           meta={"asks": len(corrections.get(key, [])) + 1}))
            del pending[key]
        else:
            corrections.setdefault(key, []).append((text, redact(problem)))
