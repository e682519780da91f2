"""Tiny models, batches and logits on both sides (cast_jax and transformers) for the weight tests."""

from __future__ import annotations

import dataclasses
import functools

import jax
import numpy as np

from cast_jax.models.gemma import GemmaConfig
from cast_jax.models.paligemma import PaliGemma, PaliGemmaConfig
from cast_jax.models.siglip import SigLIPConfig
from cast_jax.tokenizers.prompt import build_text_batch
from cast_jax.tokenizers.vocab import NEWLINE_ID, VocabLayout
from cast_jax.weights.tree import expected_shapes, unflatten

BASE_VOCAB = 300  # the piece count of the session's tiny sentencepiece model (tests/conftest.py)
VISION = SigLIPConfig(image_size=28, patch_size=14, width=32, depth=2, mlp_dim=64, num_heads=4)

# Gemma shapes whose reshapes differ: N*H != D with multi-query (PaliGemma's K = 1), grouped kv heads
# (1 < K < N), and K == N, which big_vision stores as one fused qkv_einsum.
TEXT_CONFIGS = {
    "mq_nh_ne_d": GemmaConfig(width=48, depth=2, mlp_dim=96, num_heads=4, num_kv_heads=1, head_dim=16),
    "gqa": GemmaConfig(width=32, depth=2, mlp_dim=64, num_heads=4, num_kv_heads=2, head_dim=12, rope_base=500.0),
    "mha_qkv": GemmaConfig(width=32, depth=2, mlp_dim=64, num_heads=2, num_kv_heads=2, head_dim=16),
}


def tiny_config(name: str, num_action_tokens: int = 0) -> PaliGemmaConfig:
    return PaliGemmaConfig(vision=VISION, text=TEXT_CONFIGS[name],
                           vocab=VocabLayout(base_size=BASE_VOCAB, num_action_tokens=num_action_tokens))


def random_params(config: PaliGemmaConfig, seed: int = 0, scale: float = 0.2) -> dict:
    """Every leaf random, norms and biases included (a zero-initialized leaf would hide a mapping bug)."""
    rng = np.random.default_rng(seed)
    shapes = expected_shapes(config)
    return unflatten({k: (scale * rng.standard_normal(shape)).astype(np.float32) for k, shape in shapes.items()})


@dataclasses.dataclass(frozen=True)
class Batch:
    image: np.ndarray  # uint8 [B, S, S, 3]
    tokens: np.ndarray  # int32 [B, T]
    input_mask: np.ndarray  # bool [B, T]
    mask_ar: np.ndarray  # bool [B, T]


def padded_batch(config: PaliGemmaConfig, seed: int = 0, *, suffix: bool = True) -> Batch:
    """Three examples of different prompt (and suffix) lengths, padded at the end."""
    rng = np.random.default_rng(seed)
    top = config.vocab.base_size
    prompts = [rng.integers(5, top, n).tolist() for n in (1, 4, 7)]
    suffixes = [rng.integers(5, top, n).tolist() for n in (3, 1, 2)] if suffix else None
    text = build_text_batch(prompts, suffixes, max_prefix_len=10, max_suffix_len=5 if suffix else 0,
                            newline_id=NEWLINE_ID)
    size = config.vision.image_size
    image = rng.integers(0, 256, (len(prompts), size, size, 3), dtype=np.uint8)
    return Batch(image, text["tokens"], text["input_mask"], text["mask_ar"])


@functools.partial(jax.jit, static_argnums=0)
def _apply(config: PaliGemmaConfig, params, image, tokens, input_mask, mask_ar) -> jax.Array:
    return PaliGemma(config).apply({"params": params}, image, tokens, input_mask, mask_ar)


def our_logits(config: PaliGemmaConfig, params, batch: Batch) -> np.ndarray:
    """float32 [B, T, V] from cast_jax."""
    return np.asarray(_apply(config, params, batch.image, batch.tokens, batch.input_mask, batch.mask_ar))


def hf_inputs(config: PaliGemmaConfig, batch: Batch) -> dict:
    """The same batch as transformers takes it: <image> ids first, prefix-LM mask via token_type_ids."""
    import torch

    b, p = batch.tokens.shape[0], config.vision.num_patches
    pixels = batch.image.astype(np.float32) / 127.5 - 1.0
    with_image = lambda fill, text: torch.from_numpy(np.concatenate([np.full((b, p), fill), text], 1).astype(np.int64))
    return {
        "input_ids": with_image(config.vocab.image_token_id, batch.tokens),
        "attention_mask": with_image(1, batch.input_mask),
        "token_type_ids": with_image(0, batch.mask_ar),  # 0: image and prefix (bidirectional), 1: suffix
        "pixel_values": torch.from_numpy(pixels.transpose(0, 3, 1, 2).copy()),
    }


def hf_logits(model, config: PaliGemmaConfig, batch: Batch) -> np.ndarray:
    """float32 [B, T, V] from transformers (text positions only)."""
    import torch

    with torch.no_grad():
        out = model(**hf_inputs(config, batch))
    return out.logits[:, config.vision.num_patches:].float().numpy()


def relative_error(ours: np.ndarray, ref: np.ndarray, mask: np.ndarray) -> tuple[float, float]:
    """(max |ours - ref|, max |ref|) over the real (unpadded) positions; [B, T, V] arrays, mask [B, T]."""
    assert ours.shape == ref.shape, (ours.shape, ref.shape)
    diff = float(np.max(np.abs(ours - ref)[mask]))
    return diff, float(np.max(np.abs(ref)[mask]))


def load_hf(path):
    """from_pretrained in float32 with eager attention; asserts that every tensor was loaded."""
    import torch
    from transformers import PaliGemmaForConditionalGeneration

    model, info = PaliGemmaForConditionalGeneration.from_pretrained(
        path, dtype=torch.float32, attn_implementation="eager", output_loading_info=True)
    problems = {k: v for k, v in info.items() if v}
    assert not problems, problems
    return model.eval()
