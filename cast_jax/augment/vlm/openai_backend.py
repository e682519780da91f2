"""Backend `openai`: any OpenAI-compatible chat-completions endpoint (OpenAI, vLLM, Ollama, Gemini's
compatible endpoint), over the standard library's HTTP client so that retries are ours alone.

The wire request is the prompt and the images (base64 data URLs) in one user turn, with `response_format`
{"type": "json_schema"} carrying the stage's schema; a re-ask adds the invalid answer and a correction turn.
`ref` is never sent.
"""

from __future__ import annotations

import base64
import http.client
import json
import urllib.error
import urllib.parse
import urllib.request
from typing import Any

from cast_jax.augment.vlm.base import VLMRequest, image_mime_type, thaw_json
from cast_jax.augment.vlm.remote import Corrections, Reply, correction_text
from cast_jax.augment.vlm.secrets import redact
from cast_jax.augment.vlm.transport import TransientError, parse_retry_after, status_error

DEFAULT_BASE_URL = "https://api.openai.com/v1"
KEY_ENV = ("OPENAI_API_KEY",)
LOCAL_HOSTS = ("127.0.0.1", "localhost", "::1")


def is_local(base_url: str) -> bool:
    return urllib.parse.urlparse(base_url).hostname in LOCAL_HOSTS


def messages(request: VLMRequest, corrections: Corrections) -> list[dict[str, Any]]:
    content: list[dict[str, Any]] = [{"type": "text", "text": request.prompt}]
    for image in request.images:
        url = f"data:{image_mime_type(image)};base64,{base64.b64encode(image).decode()}"
        content.append({"type": "image_url", "image_url": {"url": url}})
    out: list[dict[str, Any]] = [{"role": "user", "content": content}]
    for text, problem in corrections:
        out += [{"role": "assistant", "content": text}, {"role": "user", "content": correction_text(problem)}]
    return out


class OpenAIClient:
    """POSTs {base_url}/chat/completions; `key` None for a local server that needs none."""

    provider = "openai"

    def __init__(self, model: str, base_url: str, key: str | None, timeout_s: float) -> None:
        self.model, self.url, self.timeout_s = model, base_url.rstrip("/") + "/chat/completions", timeout_s
        self._headers = {"Content-Type": "application/json", **({"Authorization": f"Bearer {key}"} if key else {})}
        # A local server is reached directly, whatever proxy the environment names.
        self._opener = urllib.request.build_opener(urllib.request.ProxyHandler({} if is_local(base_url) else None))

    def body(self, request: VLMRequest, corrections: Corrections) -> dict[str, Any]:
        return {"model": self.model, "messages": messages(request, corrections),
                "response_format": {"type": "json_schema", "json_schema": {
                    "name": request.stage, "schema": thaw_json(request.schema), "strict": True}}}

    def send(self, request: VLMRequest, corrections: Corrections) -> Reply:
        data = json.dumps(self.body(request, corrections)).encode()
        http_request = urllib.request.Request(self.url, data=data, headers=self._headers, method="POST")
        try:
            with self._opener.open(http_request, timeout=self.timeout_s) as response:
                payload = response.read()
        except urllib.error.HTTPError as e:
            detail = redact(e.read().decode(errors="replace"))
            raise status_error(e.code, detail, parse_retry_after(e.headers.get("Retry-After"))) from None
        except TimeoutError as e:
            raise TransientError(f"timed out after {self.timeout_s:g} s ({e})") from None
        except (urllib.error.URLError, http.client.HTTPException, ConnectionError, OSError) as e:
            raise TransientError(redact(f"connection failed: {getattr(e, 'reason', e)}")) from None
        try:
            envelope = json.loads(payload)
            text = envelope["choices"][0]["message"]["content"] or ""
        except (ValueError, KeyError, IndexError, TypeError) as e:
            raise TransientError(f"malformed response envelope ({type(e).__name__}: {str(e)[:100]})") from None
        usage = envelope.get("usage") or {}
        return Reply(text, usage.get("prompt_tokens"), usage.get("completion_tokens"))
