"""Prices per model and the per-request estimate that the dry run prints and the cost guard checks.

Estimates, by documented rules rather than a tokenizer (exact counts need the provider's):
  * text: ceil(characters / 4) tokens, the providers' own rule of thumb for English;
  * images, gemini: 258 tokens for an image of at most 384 x 384 pixels, else 258 per 768 x 768 tile
    (Gemini 2.x); openai: 85 + 170 per 512 x 512 tile after fitting the image in 2048 x 2048 and its short
    side in 768 (the "high detail" rule of GPT-4o-class models);
  * output: `TYPICAL_ANSWER_TOKENS` of the stage plus the model's `thinking_tokens` (reasoning tokens are
    billed as output; Gemini 2.5 Pro always thinks).
Prices are USD per million tokens as published in 2025 (standard tier, prompts under 200k tokens); batch
mode bills `batch_discount` of them. Override with vlm.price_input_per_mtok / vlm.price_output_per_mtok.
"""

from __future__ import annotations

import dataclasses
import io
import math
import threading

from PIL import Image

from cast_jax.augment.vlm.base import COUNTERFACTUAL, DESCRIBE, FILTER, SUMMARIZE, VLMRequest, canonical_json
from cast_jax.augment.vlm.wrappers import BudgetExceeded


@dataclasses.dataclass(frozen=True)
class Price:
    """USD per million input and output tokens, and reasoning tokens expected per request (billed as output)."""

    input_per_mtok: float
    output_per_mtok: float
    thinking_tokens: int = 0

    def cost(self, input_tokens: int, output_tokens: int) -> float:
        return (input_tokens * self.input_per_mtok + output_tokens * self.output_per_mtok) / 1e6


PRICES: dict[str, Price] = {
    "gemini-2.5-pro": Price(1.25, 10.0, thinking_tokens=512),
    "gemini-2.5-flash": Price(0.30, 2.50, thinking_tokens=256),
    "gemini-2.5-flash-lite": Price(0.10, 0.40),
    "gemini-2.0-flash": Price(0.10, 0.40),
    "gpt-4o": Price(2.50, 10.0),
    "gpt-4o-mini": Price(0.15, 0.60),
    "gpt-4.1": Price(2.00, 8.00),
    "gpt-4.1-mini": Price(0.40, 1.60),
}
FREE = Price(0.0, 0.0)  # a model not in the table (a local vLLM or Ollama server) unless prices are given
BATCH_DISCOUNT = 0.5  # Gemini batch prediction bills half the online price
TYPICAL_ANSWER_TOKENS: dict[str, int] = {DESCRIBE: 90, SUMMARIZE: 80, FILTER: 60, COUNTERFACTUAL: 220}
TYPICAL_DESCRIPTION_CHARS = 330  # a describe answer's text, for summarize prompts built from answers not yet given
CHARS_PER_TOKEN = 4


def price_for(model: str, input_per_mtok: float = -1.0, output_per_mtok: float = -1.0,
              discount: float = 1.0) -> Price:
    """The table's price of `model` (its longest matching prefix; FREE if none), overridden where >= 0."""
    matches = [name for name in PRICES if model.startswith(name)]
    base = PRICES[max(matches, key=len)] if matches else FREE
    price = Price(base.input_per_mtok if input_per_mtok < 0 else input_per_mtok,
                  base.output_per_mtok if output_per_mtok < 0 else output_per_mtok, base.thinking_tokens)
    return dataclasses.replace(price, input_per_mtok=price.input_per_mtok * discount,
                               output_per_mtok=price.output_per_mtok * discount)


def text_tokens(text: str) -> int:
    return math.ceil(len(text) / CHARS_PER_TOKEN)


def image_tokens(width: int, height: int, provider: str) -> int:
    """Input tokens of one image by the provider's rule (module docstring)."""
    if provider == "gemini":
        if width <= 384 and height <= 384:
            return 258
        return 258 * math.ceil(width / 768) * math.ceil(height / 768)
    scale = min(1.0, 2048 / max(width, height))
    w, h = width * scale, height * scale
    scale = min(1.0, 768 / min(w, h))
    return 85 + 170 * math.ceil(w * scale / 512) * math.ceil(h * scale / 512)


def image_size(data: bytes) -> tuple[int, int]:
    with Image.open(io.BytesIO(data)) as image:
        return image.size


@dataclasses.dataclass(frozen=True)
class Estimate:
    input_tokens: int
    output_tokens: int
    cost_usd: float


class Estimator:
    """Estimates a request's tokens and cost for one provider ("gemini" or "openai") and price."""

    def __init__(self, provider: str, price: Price) -> None:
        self.provider, self.price = provider, price

    def __call__(self, request: VLMRequest, extra_prompt_chars: int = 0) -> Estimate:
        images = sum(image_tokens(*image_size(image), self.provider) for image in request.images)
        tokens_in = text_tokens(request.prompt) + extra_prompt_chars // CHARS_PER_TOKEN + images
        tokens_in += text_tokens(canonical_json(request.schema))  # the response schema is sent too
        tokens_out = TYPICAL_ANSWER_TOKENS.get(request.stage, 100) + self.price.thinking_tokens
        return Estimate(tokens_in, tokens_out, self.price.cost(tokens_in, tokens_out))


class CostGuard:
    """Stops before the request whose estimate would take the spend past `max_cost_usd` (<= 0: no limit).

    `reserve(estimate)` before sending and `settle(estimate, actual)` after: requests in flight count at
    their estimate, answered ones at what the provider reported. The pipeline starts `spent` at what earlier
    runs paid for the answers in store: the budget is the output folder's, not one run's.
    """

    def __init__(self, max_cost_usd: float) -> None:
        self.max_cost_usd, self.spent, self._reserved, self._lock = max_cost_usd, 0.0, 0.0, threading.Lock()

    def reserve(self, estimate: float, what: str) -> None:
        with self._lock:
            if self.max_cost_usd > 0 and self.spent + self._reserved + estimate > self.max_cost_usd:
                raise BudgetExceeded(
                    f"--config.vlm.max_cost_usd={self.max_cost_usd:g}: {what} (estimated ${estimate:.4f}) would "
                    f"pass the budget (${self.spent:.4f} spent, ${self._reserved:.4f} in flight); stopped before "
                    "sending it. Every answer so far is stored: raise the budget and rerun to go on")
            self._reserved += estimate

    def settle(self, estimate: float, actual: float | None) -> None:
        with self._lock:
            self._reserved -= estimate
            self.spent += estimate if actual is None else actual
