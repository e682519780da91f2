"""KV-cache greedy decoding on cast_jax gives the same tokens as transformers' generate on the exported model."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest

from cast_jax.models.decode import generate
from cast_jax.models.paligemma import PaliGemma
from cast_jax.tokenizers.action import BinActionTokenizer
from cast_jax.tokenizers.vocab import PAD_ID
from cast_jax.weights import open_checkpoint, save_hf
from tests.weights.helpers import hf_inputs, hf_logits, load_hf, our_logits, padded_batch, random_params, tiny_config

pytestmark = pytest.mark.parity
NEW_TOKENS = 8


@pytest.mark.parametrize("name", ["gqa", "mq_nh_ne_d"])
def test_greedy_tokens_match_transformers_generate(name, tmp_path):
    import torch

    torch.set_num_threads(1)
    config = tiny_config(name, num_action_tokens=16)
    bins = BinActionTokenizer(num_bins=16, horizon=4, action_dim=2, first_token_id=config.vocab.first_action_id)
    # Start from an npz-free, HF-round-tripped model so that the new action rows are part of what is compared.
    save_hf(random_params(config, seed=11), config, tmp_path / "hf", action_tokenizer=bins)
    params = open_checkpoint(tmp_path / "hf").params()
    batch = padded_batch(config, seed=2, suffix=False)  # prompts of 3, 6 and 9 tokens, padded at the end

    ours = np.asarray(generate(PaliGemma(config), params, jnp.asarray(batch.image), jnp.asarray(batch.tokens),
                               jnp.asarray(batch.input_mask), jnp.asarray(batch.mask_ar), max_new_tokens=NEW_TOKENS))
    model = load_hf(tmp_path / "hf")
    inputs = hf_inputs(config, batch)
    p = config.vision.num_patches
    for b in range(len(batch.tokens)):  # one prompt at a time, so HF sees no padding at all
        n = p + int(batch.input_mask[b].sum())
        one = {k: v[b:b + 1, :n] if k != "pixel_values" else v[b:b + 1] for k, v in inputs.items()}
        with torch.no_grad():
            out = model.generate(**one, max_new_tokens=NEW_TOKENS, do_sample=False, eos_token_id=1, pad_token_id=0)
        theirs = out[0, n:].numpy()
        assert len(theirs) >= 1
        np.testing.assert_array_equal(ours[b, :len(theirs)], theirs, err_msg=f"example {b}")
        assert np.all(ours[b, len(theirs):] == PAD_ID)  # HF stops at EOS; we pad after it


def test_prefix_mask_matters_for_the_comparison(tmp_path):
    """Without token_type_ids transformers attends causally over the prefix: far outside the tolerance,
    so the parity tests above really check the prefix-LM mask."""
    import torch

    config = tiny_config("gqa")
    params = random_params(config)
    save_hf(params, config, tmp_path / "hf")
    model = load_hf(tmp_path / "hf")
    batch = padded_batch(config)
    inputs = hf_inputs(config, batch)
    del inputs["token_type_ids"]
    with torch.no_grad():
        causal = model(**inputs).logits[:, config.vision.num_patches:].numpy()
    ours = our_logits(config, params, batch)
    scale = np.max(np.abs(ours)[batch.input_mask])
    assert np.max(np.abs(causal - ours)[batch.input_mask]) > 1e-2 * scale
    assert np.max(np.abs(hf_logits(model, config, batch) - ours)[batch.input_mask]) <= 1e-4 * scale
