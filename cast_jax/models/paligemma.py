"""PaliGemma: SigLIP image tokens + prefix-LM Gemma, in big_vision's parameter layout.

Parameters are ``{"img": <SigLIP tree>, "llm": <Gemma tree>}`` (see siglip.py and gemma.py), i.e. the keys of
a big_vision checkpoint without the leading ``params/``. The full input sequence is
``[image tokens (P) | text tokens (T)]``; image tokens are real, bidirectional prefix tokens.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from cast_jax.models import attention
from cast_jax.models.common import check_remat_policy, dtype_of
from cast_jax.models.gemma import Gemma, GemmaConfig, KVCache
from cast_jax.models.siglip import SigLIP, SigLIPConfig
from cast_jax.tokenizers.vocab import VocabLayout


@dataclasses.dataclass(frozen=True)
class PaliGemmaConfig:
    """Every size of the model; `dtype` is the compute dtype, `param_dtype` the storage dtype."""

    vision: SigLIPConfig = dataclasses.field(default_factory=SigLIPConfig)
    text: GemmaConfig = dataclasses.field(default_factory=GemmaConfig)
    vocab: VocabLayout = dataclasses.field(default_factory=VocabLayout)
    dtype: str = "float32"
    param_dtype: str = "float32"
    remat_policy: str = "none"

    def __post_init__(self):
        dtype_of(self.dtype), dtype_of(self.param_dtype)
        check_remat_policy(self.remat_policy)

    @property
    def vocab_size(self) -> int:
        """Rows of the token embedding (base vocabulary + <image> + action tokens, padded)."""
        return self.vocab.num_rows

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> PaliGemmaConfig:
        return cls(vision=SigLIPConfig(**d["vision"]), text=GemmaConfig(**d["text"]), vocab=VocabLayout(**d["vocab"]),
                   **{k: v for k, v in d.items() if k not in ("vision", "text", "vocab")})


# PaliGemma 1 (3B): SigLIP So400m/14 + Gemma 2B; the variants differ only in the image resolution.
VARIANTS: dict[str, int] = {"3b-224": 224, "3b-448": 448, "3b-896": 896}


def get_config(variant: str, *, num_action_tokens: int = 0, **overrides: Any) -> PaliGemmaConfig:
    """A named PaliGemma size (`3b-224`, `3b-448`, `3b-896`) with `num_action_tokens` action bins."""
    if variant not in VARIANTS:
        raise ValueError(f"unknown PaliGemma variant {variant!r}; known: {sorted(VARIANTS)}")
    return PaliGemmaConfig(
        vision=SigLIPConfig(image_size=VARIANTS[variant]),
        text=GemmaConfig(),
        vocab=VocabLayout(num_action_tokens=num_action_tokens),
        **overrides,
    )


def image_to_model_range(image: jax.Array) -> jax.Array:
    """uint8 [..., 3] in [0, 255] -> float in [-1, 1]; float input is assumed to be in [-1, 1] already."""
    if image.dtype == jnp.uint8:
        return image.astype(jnp.float32) / 127.5 - 1.0
    return image


class PaliGemma(nn.Module):
    config: PaliGemmaConfig

    def setup(self):
        c = self.config
        kw = {"dtype": dtype_of(c.dtype), "param_dtype": dtype_of(c.param_dtype), "remat_policy": c.remat_policy}
        self.img = SigLIP(c.vision, c.text.width, **kw)
        self.llm = Gemma(c.text, c.vocab_size, **kw)

    def embed_image(self, image: jax.Array) -> jax.Array:
        """uint8 or [-1, 1] float [B, S, S, 3] -> image tokens [B, P, D] (not scaled by sqrt(D))."""
        return self.img(image_to_model_range(image))

    def _embed_sequence(self, image, tokens, input_mask, mask_ar):
        img = self.embed_image(image)
        x = jnp.concatenate([img, self.llm.embed(tokens).astype(img.dtype)], axis=1)
        ones = jnp.ones(img.shape[:2], bool)
        full_input_mask = jnp.concatenate([ones, input_mask.astype(bool)], axis=1)
        full_mask_ar = jnp.concatenate([jnp.zeros_like(ones), mask_ar.astype(bool)], axis=1)
        return x, full_input_mask, full_mask_ar

    def __call__(
        self,
        image: jax.Array,
        tokens: jax.Array,
        input_mask: jax.Array,
        mask_ar: jax.Array,
        logits_positions: jax.Array | None = None,
        token_ids: jax.Array | None = None,
    ) -> jax.Array:
        """Next-token logits.

        Args:
          image: [B, S, S, 3] uint8 (or float in [-1, 1]).
          tokens: int [B, T]; input_mask, mask_ar: bool [B, T] (see tokenizers/prompt.py).
          logits_positions: optional int [B, M] indices into the *text* sequence; only those rows are projected
            onto the vocabulary (the V-wide matmul dominates otherwise). Row j predicts token j + 1.
          token_ids: optional int [K]: project onto these vocabulary rows only.

        Returns:
          float32 logits [B, T, V], or [B, M, V] with `logits_positions`; K instead of V with `token_ids`.
        """
        x, full_input_mask, full_mask_ar = self._embed_sequence(image, tokens, input_mask, mask_ar)
        mask = attention.make_attention_mask(full_input_mask, full_mask_ar)
        hidden, _ = self.llm(x, attention.positions_from_mask(full_input_mask), mask)
        hidden = hidden[:, -tokens.shape[1]:]
        if logits_positions is not None:
            hidden = jnp.take_along_axis(hidden, logits_positions[..., None], axis=1)
        return self.llm.logits(hidden, token_ids)

    def prefill(
        self, image: jax.Array, tokens: jax.Array, input_mask: jax.Array, mask_ar: jax.Array, cache_size: int,
        token_ids: jax.Array | None = None,
    ) -> tuple[jax.Array, KVCache, jax.Array, jax.Array]:
        """Runs the prompt (padded at the end) into a fresh KV cache of `cache_size` >= P + T slots.

        Returns:
          logits [B, V] after the last real token ([B, K] over `token_ids` int [K] if given), the cache,
          cache_mask bool [B, cache_size] (filled slots), and next_position int [B] (the position id of the
          first generated token).
        """
        x, full_input_mask, full_mask_ar = self._embed_sequence(image, tokens, input_mask, mask_ar)
        b, length = full_input_mask.shape
        if cache_size < length:
            raise ValueError(f"cache_size {cache_size} is smaller than the prompt ({length} tokens with the image)")
        pad = cache_size - length
        mask = jnp.pad(attention.make_attention_mask(full_input_mask, full_mask_ar), ((0, 0), (0, 0), (0, pad)))
        last = jnp.max(jnp.where(full_input_mask, jnp.arange(length), -1), axis=1)
        # Only the last real token's hidden state is read: the last layer's output is computed there alone.
        hidden, cache = self.llm.prefill(x, attention.positions_from_mask(full_input_mask), mask,
                                         self.llm_cache(b, cache_size), last[:, None])
        logits = self.llm.logits(hidden[:, 0], token_ids)
        cache_mask = jnp.pad(full_input_mask, ((0, 0), (0, pad)))
        return logits, cache, cache_mask, jnp.sum(full_input_mask, axis=1, dtype=jnp.int32)

    def decode_step(
        self, token: jax.Array, cache: KVCache, cache_mask: jax.Array, position: jax.Array, cache_index: jax.Array,
        token_ids: jax.Array | None = None,
    ) -> tuple[jax.Array, KVCache, jax.Array]:
        """Feeds one token per example at slot `cache_index`; returns logits [B, V] ([B, K] over `token_ids`),
        cache, cache_mask."""
        cache_mask = jax.lax.dynamic_update_slice_in_dim(
            cache_mask, jnp.ones((cache_mask.shape[0], 1), bool), cache_index, axis=1
        )
        x = self.llm.embed(token[:, None])
        hidden, cache = self.llm(x, position[:, None], cache_mask[:, None, :], cache, cache_index)
        return self.llm.logits(hidden[:, 0], token_ids), cache, cache_mask

    def llm_cache(self, batch_size: int, cache_size: int) -> KVCache:
        t = self.config.text
        shape = (t.depth, batch_size, cache_size, t.num_kv_heads, t.head_dim)
        dtype = dtype_of(self.config.dtype)
        return jnp.zeros(shape, dtype), jnp.zeros(shape, dtype)


def init_params(config: PaliGemmaConfig, rng: jax.Array, batch_size: int = 1) -> Any:
    """Random parameters (use `jax.eval_shape(lambda: init_params(...))` for shapes without memory)."""
    model = PaliGemma(config)
    image = jnp.zeros((batch_size, config.vision.image_size, config.vision.image_size, 3), jnp.uint8)
    tokens = jnp.zeros((batch_size, 2), jnp.int32)
    mask = jnp.ones((batch_size, 2), bool)
    return model.init(rng, image, tokens, mask, mask)["params"]


def count_params(params: Any) -> int:
    return sum(int(x.size) for x in jax.tree.leaves(params))
