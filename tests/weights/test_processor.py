"""An exported model used the Hugging Face way: AutoProcessor on an image and the prompt, `generate` restricted to
the action tokens, the tokens decoded with action_tokenizer.json alone -> the actions of `VLAPolicy.act`, with a
tokenizer laid out as PaliGemma's ("\\n" at 108) and with one cast_jax trains itself ("\\n" elsewhere)."""

from __future__ import annotations

import dataclasses
import io
import json

import numpy as np
import pytest
import sentencepiece as spm

from cast_jax.data.batches import TokenizerSpec
from cast_jax.data.normalization import ActionNormalization, maps_to_json
from cast_jax.models.paligemma import PaliGemmaConfig
from cast_jax.policies.vla import KIND, VLAPolicy
from cast_jax.tokenizers.action import BinActionTokenizer
from cast_jax.tokenizers.text import TextTokenizer
from cast_jax.tokenizers.training import train_sentencepiece
from cast_jax.tokenizers.vocab import NEWLINE_ID, VocabLayout
from cast_jax.weights import save_hf
from tests.conftest import CORPUS
from tests.weights.helpers import random_params, tiny_config

pytestmark = pytest.mark.parity
INSTRUCTIONS = ["move to the blue garbage bin", "turn left at the end of the hallway", "stop"]


def gemma_like_tokenizer(path, vocab_size: int) -> str:
    """A small BPE model with Gemma's special ids, "\\n" included (108, after placeholder pieces as in Gemma):
    the processor tokenizes the prompt's newline with the tokenizer, cast_jax's prompt layout writes id 108."""
    model = io.BytesIO()
    unused = [f"<unused{i}>" for i in range(NEWLINE_ID - 4)]
    spm.SentencePieceTrainer.Train(
        sentence_iterator=iter(CORPUS), model_writer=model, model_type="bpe", vocab_size=vocab_size, pad_id=0,
        eos_id=1, bos_id=2, unk_id=3, user_defined_symbols=[*unused, "\n"], normalization_rule_name="identity",
        add_dummy_prefix=False, remove_extra_whitespaces=False, byte_fallback=True, hard_vocab_limit=False,
        character_coverage=1.0, minloglevel=2)
    path.write_bytes(model.getvalue())
    assert spm.SentencePieceProcessor(model_file=str(path)).PieceToId("\n") == NEWLINE_ID
    return str(path)


def small_config(num_action_tokens: int = 0, base_size: int = 512) -> PaliGemmaConfig:
    """The tiny test model; by default with room in its vocabulary for Gemma's special pieces and the bytes."""
    config = tiny_config("gqa")
    return dataclasses.replace(config, vocab=VocabLayout(base_size=base_size, num_action_tokens=num_action_tokens))


def tokenizer_and_config(kind: str, tmp_path, num_action_tokens: int) -> tuple[str, PaliGemmaConfig]:
    """The tokenizer's path and the tiny model: `gemma_like_tokenizer` ("\\n" at 108) for "gemma_like"; for
    "trained", cast_jax's own trainer at a config's size (`config.tokenizer.train_vocab_size` 300), which puts "\\n"
    at another id, with the model's base vocabulary its pieces, as a run with such a tokenizer builds it."""
    if kind == "gemma_like":
        config = small_config(num_action_tokens)
        return gemma_like_tokenizer(tmp_path / "tok.model", config.vocab.base_size), config
    path = str(train_sentencepiece(CORPUS, tmp_path / "trained.model", vocab_size=300))
    tokenizer = TextTokenizer(path)
    assert tokenizer.newline_id != NEWLINE_ID  # the case this covers
    return path, small_config(num_action_tokens, base_size=tokenizer.vocab_size)


def decode_with_action_tokenizer_json(tokens: np.ndarray, spec: dict) -> np.ndarray:
    """What a user of the export writes from action_tokenizer.json: token -> bin centre, [H, D]."""
    width = (spec["high"] - spec["low"]) / spec["num_bins"]
    values = spec["low"] + (tokens - spec["first_token_id"] + 0.5) * width
    return values.reshape(spec["horizon"], spec["action_dim"])


@pytest.mark.slow  # ~35 s each on 2 CPU cores: transformers' generate, one call per instruction
@pytest.mark.parametrize("tokenizer", ["gemma_like", "trained"])
def test_auto_processor_and_generate_give_the_actions_of_act(tmp_path, tokenizer):
    import torch
    import transformers

    torch.set_num_threads(1)
    spm_path, config = tokenizer_and_config(tokenizer, tmp_path, num_action_tokens=16)
    bins = BinActionTokenizer(num_bins=16, horizon=4, action_dim=2, first_token_id=config.vocab.first_action_id)
    params = random_params(config, seed=3)
    metadata = {"policy": KIND, "model": config.to_dict(),
                "tokenizer": TokenizerSpec(spm_model=spm_path, action=bins, max_prefix_len=40).to_metadata(),
                "action_normalization": maps_to_json({"sim": ActionNormalization.identity(2)})}
    policy = VLAPolicy(metadata, params)
    out = save_hf(params, config, tmp_path / "hf", tokenizer=spm_path, action_tokenizer=bins)

    processor = transformers.AutoProcessor.from_pretrained(out)
    model = transformers.PaliGemmaForConditionalGeneration.from_pretrained(out).eval()
    spec = json.loads((out / "action_tokenizer.json").read_text())
    action_ids = range(spec["first_token_id"], spec["first_token_id"] + spec["num_bins"])
    suppress = [i for i in range(model.config.text_config.vocab_size) if i not in action_ids]
    rng = np.random.default_rng(0)
    size = config.vision.image_size
    chunks = []
    for instruction in INSTRUCTIONS:
        image = rng.integers(0, 256, (size, size, 3), dtype=np.uint8)
        inputs = processor(images=image, text=instruction, return_tensors="pt")
        ours = policy.inputs(image[None], [instruction])
        prompt = [config.vocab.image_token_id] * config.vision.num_patches + ours.tokens[0][ours.input_mask[0]].tolist()
        assert inputs["input_ids"][0].tolist() == prompt  # the whole prefix, the tokenizer's "\\n" included
        with torch.no_grad():
            generated = model.generate(**inputs, max_new_tokens=spec["horizon"] * spec["action_dim"],
                                       do_sample=False, suppress_tokens=suppress)
        tokens = generated[0, inputs["input_ids"].shape[1]:].numpy()
        np.testing.assert_array_equal(tokens, policy.act_tokens(image, instruction))
        chunk = decode_with_action_tokenizer_json(tokens, spec)
        np.testing.assert_allclose(chunk, policy.act(image, instruction), atol=1e-6)
        chunks.append(chunk)
    assert len({c.tobytes() for c in chunks}) > 1  # the comparison sees different outputs


def test_processor_pixels_are_the_model_inputs_of_training(tmp_path):
    """At the model's resolution the processor's pixel values are cast_jax's image_to_model_range."""
    import transformers

    from cast_jax.models.paligemma import image_to_model_range

    config = small_config()
    spm_path = gemma_like_tokenizer(tmp_path / "tok.model", config.vocab.base_size)
    out = save_hf(random_params(config), config, tmp_path / "hf", tokenizer=spm_path)
    processor = transformers.AutoProcessor.from_pretrained(out)
    size = config.vision.image_size
    image = np.random.default_rng(1).integers(0, 256, (size, size, 3), dtype=np.uint8)
    pixels = processor(images=image, text="stop", return_tensors="np")["pixel_values"][0].transpose(1, 2, 0)
    np.testing.assert_allclose(pixels, np.asarray(image_to_model_range(image)), atol=1e-6)
    assert processor.image_processor.size == {"height": size, "width": size}
    assert processor.image_seq_length == config.vision.num_patches
