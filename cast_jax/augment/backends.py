"""The VLM backend a config names (vlm.backend), with its price and the wrappers a network backend needs.

    oracle, noisy_oracle   answers from the generated scenes (cast_jax.augment.vlm.oracle); free
    tabletop_oracle        manipulation counterfactual tasks from the tabletop's scenes.json
                           (cast_jax.augment.vlm.tabletop_oracle); free
    openai                 an OpenAI-compatible endpoint (cast_jax.augment.vlm.openai_backend)
    gemini                 Google's Gemini API or Vertex AI, vlm.mode online or batch
                           (cast_jax.augment.vlm.gemini_backend; needs the `vlm` extra)
"""

from __future__ import annotations

from pathlib import Path

import ml_collections

from cast_jax.augment.vlm import NoisyOracleBackend, OracleBackend, ValidatingBackend, VLMBackend
from cast_jax.augment.vlm.limits import RateLimiter
from cast_jax.augment.vlm.pricing import BATCH_DISCOUNT, CostGuard, Estimator, Price, price_for
from cast_jax.augment.vlm.remote import RemoteBackend
from cast_jax.augment.vlm.transport import RetryPolicy
from cast_jax.errors import ConfigError

BACKENDS = ("oracle", "noisy_oracle", "tabletop_oracle", "gemini", "openai")
NETWORK = ("gemini", "openai")
MODES = ("online", "batch")
DEFAULT_MODEL = {"gemini": "gemini-2.5-pro", "openai": "gpt-4o-mini"}


def model(config: ml_collections.ConfigDict) -> str:
    return config.vlm.model or DEFAULT_MODEL.get(config.vlm.backend, "")


def check(config: ml_collections.ConfigDict) -> None:
    """ConfigError naming the first vlm field that cannot work."""
    v = config.vlm
    checks = [
        ("backend", v.backend in BACKENDS, " or ".join(BACKENDS)),
        ("batch_size", v.batch_size >= 1, ">= 1"),
        ("mode", v.mode in MODES and (v.mode == "online" or v.backend == "gemini"),
         "online, or batch with --config.vlm.backend=gemini"),
        ("concurrency", v.concurrency >= 1, ">= 1"),
        ("max_attempts", v.max_attempts >= 1, ">= 1"),
        ("max_reasks", v.max_reasks >= 0, ">= 0"),
        ("max_cost_usd", v.max_cost_usd >= 0, ">= 0 (0 = no limit)"),
        ("rpm", v.rpm >= 0, ">= 0 (0 = no limit)"),
        ("tpm", v.tpm >= 0, ">= 0 (0 = no limit)"),
        ("timeout_s", v.timeout_s > 0, "> 0"),
        ("poll_s", v.poll_s > 0, "> 0"),
    ]
    for field, ok, expected in checks:
        if not ok:
            raise ConfigError(f"--config.vlm.{field}={v[field]!r}: expected {expected}")
    manipulation = config.get("domain", "nav") == "manip"
    if v.backend in ("oracle", "noisy_oracle", "tabletop_oracle") and manipulation != (v.backend == "tabletop_oracle"):
        raise ConfigError(f"--config.vlm.backend={v.backend!r}: the oracle of "
                          + ("manipulation runs is tabletop_oracle" if manipulation else
                             "navigation runs is oracle or noisy_oracle (tabletop_oracle answers augment:manip)"))


def provider(config: ml_collections.ConfigDict) -> str:
    """Whose image-token rule applies: gemini's for gemini models (also through the openai backend)."""
    return "gemini" if config.vlm.backend == "gemini" or model(config).startswith("gemini") else "openai"


def price(config: ml_collections.ConfigDict) -> Price:
    """The model's price (pricing.PRICES, overridden by vlm.price_*), halved in gemini batch mode."""
    if config.vlm.backend not in NETWORK:
        return Price(0.0, 0.0)
    discount = BATCH_DISCOUNT if config.vlm.mode == "batch" else 1.0
    return price_for(model(config), config.vlm.price_input_per_mtok, config.vlm.price_output_per_mtok, discount)


def estimator(config: ml_collections.ConfigDict) -> Estimator:
    return Estimator(provider(config), price(config))


def make(config: ml_collections.ConfigDict, src: Path, answers: Path, guard: CostGuard | None = None) -> VLMBackend:
    """The configured backend; `answers` is the answer store's folder (where batch mode keeps its job names).

    A network backend checks its spend against `guard` (by default a new one for vlm.max_cost_usd).
    """
    v = config.vlm
    if v.backend == "oracle":
        return ValidatingBackend(OracleBackend(root=src))
    if v.backend == "tabletop_oracle":
        from cast_jax.augment.vlm.tabletop_oracle import TabletopOracleBackend

        return ValidatingBackend(TabletopOracleBackend(src))
    if v.backend == "noisy_oracle":
        return ValidatingBackend(NoisyOracleBackend(v.accuracy_hindsight, v.accuracy_counterfactual, v.seed,
                                                    root=src))
    guard = guard or CostGuard(v.max_cost_usd)
    if v.backend == "gemini":
        from cast_jax.augment.vlm import gemini_backend

        if v.mode == "batch":
            return gemini_backend.GeminiBatchBackend(
                gemini_backend.client(v.base_url, v.api_key_file, v.vertex_project, v.vertex_location, v.timeout_s),
                model(config), price(config), guard, answers / gemini_backend.JOBS_FILE, v.poll_s,
                v.max_reasks, RetryPolicy(v.max_attempts, v.retry_base_s), config.progress)
        client = gemini_backend.GeminiClient(
            gemini_backend.client(v.base_url, v.api_key_file, v.vertex_project, v.vertex_location, v.timeout_s),
            model(config), v.timeout_s)
        name = f"gemini/{model(config)}" + (f"@{v.base_url}" if v.base_url else "")
    else:
        from cast_jax.augment.vlm import openai_backend, secrets

        base_url = v.base_url or openai_backend.DEFAULT_BASE_URL
        key = secrets.api_key(openai_backend.KEY_ENV, v.api_key_file, required=not openai_backend.is_local(base_url),
                              what=f"--config.vlm.backend=openai at {base_url}")
        client = openai_backend.OpenAIClient(model(config), base_url, key, v.timeout_s)
        name = f"openai/{model(config)}@{base_url}"
    return RemoteBackend(client, name, price(config), guard, RateLimiter(v.rpm, v.tpm),
                         RetryPolicy(v.max_attempts, v.retry_base_s), v.concurrency, v.max_reasks, config.progress,
                         config.seed)
