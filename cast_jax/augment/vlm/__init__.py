"""The VLM layer of the augmentation pipeline: content-addressed requests, backends, the answer store.

    from cast_jax.augment import prompts
    from cast_jax.augment.vlm import AnswerStore, CachedBackend, NoisyOracleBackend, ValidatingBackend

    backend = ValidatingBackend(NoisyOracleBackend(accuracy_hindsight=0.6, root=data_root))
    with AnswerStore(out_dir / "vlm_answers", backend.name) as store:   # a rerun answers from here
        vlm = CachedBackend(backend, store)
        request = prompts.summarize_request(descriptions, {"trajectory": "sim_office/s0_00000", "start": 0, "end": 24})
        (response,) = vlm.answer([request])                              # joined by request.id
        instructions = prompts.parse_summarize(response.answer)
    print(vlm.requests_sent, vlm.cache_hits)
"""

from cast_jax.augment.vlm.base import (
    COUNTERFACTUAL,
    DESCRIBE,
    FILTER,
    STAGES,
    SUMMARIZE,
    AnswerError,
    BackendError,
    RequestsFailed,
    StreamingBackend,
    VLMBackend,
    VLMRequest,
    VLMResponse,
    check_responses,
    image_mime_type,
)
from cast_jax.augment.vlm.oracle import NoisyOracleBackend, OracleBackend, label_correctness
from cast_jax.augment.vlm.schema import SchemaViolation, validate
from cast_jax.augment.vlm.store import AnswerStore, CachedBackend, StoreError
from cast_jax.augment.vlm.wrappers import BudgetBackend, BudgetExceeded, ValidatingBackend, validate_response

__all__ = [
    "COUNTERFACTUAL", "DESCRIBE", "FILTER", "STAGES", "SUMMARIZE",
    "AnswerError", "AnswerStore", "BackendError", "BudgetBackend", "BudgetExceeded", "CachedBackend",
    "NoisyOracleBackend", "OracleBackend", "RequestsFailed", "SchemaViolation", "StoreError", "StreamingBackend",
    "VLMBackend", "VLMRequest", "VLMResponse", "ValidatingBackend", "check_responses", "image_mime_type",
    "label_correctness", "validate", "validate_response",
]
