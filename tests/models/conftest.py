"""Tiny PaliGemma configs covering the head layouts the checkpoint formats must survive."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cast_jax.models import paligemma as pg
from cast_jax.models.gemma import GemmaConfig
from cast_jax.models.siglip import SigLIPConfig
from cast_jax.tokenizers.vocab import VocabLayout


def tiny_config(num_heads: int = 4, num_kv_heads: int = 2, head_dim: int = 16, **kw) -> pg.PaliGemmaConfig:
    """num_heads * head_dim (64) != width (48) by default, with grouped kv heads."""
    return pg.PaliGemmaConfig(
        vision=SigLIPConfig(image_size=28, patch_size=14, width=32, depth=2, mlp_dim=64, num_heads=4),
        text=GemmaConfig(width=48, depth=2, mlp_dim=96, num_heads=num_heads, num_kv_heads=num_kv_heads,
                         head_dim=head_dim),
        vocab=VocabLayout(base_size=200, num_action_tokens=16),
        **kw,
    )


def context_dependent(params):
    """The params with an 8x stronger MLP branch. With a tied embedding, a near-identity random (or briefly
    trained) network predicts one token over and over; this gives varied, context-dependent outputs, so that
    comparisons of decoded tokens are informative."""
    layers = params["llm"]["layers"]
    mlp = {**layers["mlp"], "linear": layers["mlp"]["linear"] * 8.0}
    return {**params, "llm": {**params["llm"], "layers": {**layers, "mlp": mlp}}}


HEAD_LAYOUTS = {
    "gqa": dict(num_heads=4, num_kv_heads=2, head_dim=16),
    "mqa": dict(num_heads=4, num_kv_heads=1, head_dim=8),
    "mha": dict(num_heads=2, num_kv_heads=2, head_dim=24),
}


@pytest.fixture(params=sorted(HEAD_LAYOUTS))
def layout(request) -> dict:
    return HEAD_LAYOUTS[request.param]


def random_inputs(batch: int, length: int, vocab_size: int = 200, seed: int = 0):
    """A padded batch: real lengths vary, each with a 2-token causal suffix at its end."""
    rng = np.random.default_rng(seed)
    image = jnp.asarray(rng.integers(0, 256, (batch, 28, 28, 3)), jnp.uint8)
    tokens = jnp.asarray(rng.integers(3, vocab_size, (batch, length)), jnp.int32)
    lengths = np.linspace(length, 4, batch).astype(int)
    input_mask = np.arange(length)[None] < lengths[:, None]
    mask_ar = (np.arange(length)[None] >= lengths[:, None] - 2) & input_mask
    return image, tokens, jnp.asarray(input_mask), jnp.asarray(mask_ar)


def init(config: pg.PaliGemmaConfig, seed: int = 0):
    return pg.init_params(config, jax.random.key(seed))
