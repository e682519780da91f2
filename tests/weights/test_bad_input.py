"""Bad checkpoints, configs and tokenizers: each is a CheckpointError that says what is wrong."""

from __future__ import annotations

import json
import zipfile

import numpy as np
import pytest
from safetensors.numpy import load_file, save_file

from cast_jax.tokenizers.vocab import VocabLayout
from cast_jax.weights import CheckpointError, open_checkpoint, save_hf
from cast_jax.weights.hf_tokenizer import write_tokenizer
from tests.conftest import CORPUS
from tests.weights.helpers import random_params, tiny_config


def _rewrite_npz(src, dst, edit):
    """Copies a .npz applying `edit(dict)` to its arrays."""
    with np.load(src) as f:
        arrays = {k: f[k] for k in f.files}
    edit(arrays)
    np.savez(dst, **arrays)
    return dst


def test_truncated_npz(npz_checkpoint, tmp_path):
    path, config, _ = npz_checkpoint
    data = path.read_bytes()
    (tmp_path / "cut.npz").write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match=r"cut\.npz: not a readable \.npz file"):
        open_checkpoint(tmp_path / "cut.npz", config)


def test_foreign_npz(tmp_path):
    np.savez(tmp_path / "other.npz", weights=np.zeros(3), bias=np.ones(2))
    with pytest.raises(CheckpointError, match=r"other\.npz: not a big_vision checkpoint.*'params/'.*weights"):
        open_checkpoint(tmp_path / "other.npz")


def test_npz_with_missing_unexpected_and_misshaped_keys(npz_checkpoint, tmp_path):
    path, config, _ = npz_checkpoint

    def edit(arrays):
        del arrays["params/llm/final_norm/scale"]
        arrays["params/llm/extra/w"] = np.zeros((2, 5), np.float32)
        arrays["params/img/head/bias"] = np.zeros(7, np.float32)

    bad = _rewrite_npz(path, tmp_path / "bad.npz", edit)
    with pytest.raises(CheckpointError) as e:
        open_checkpoint(bad, config)
    message = str(e.value)
    assert "bad.npz" in message
    assert "1 missing key(s)" in message and "llm/final_norm/scale (32,)" in message
    assert "1 unexpected key(s)" in message and "llm/extra/w (2, 5)" in message
    assert "img/head/bias: expected (32,), found (7,)" in message


def test_npz_of_a_different_architecture(npz_checkpoint):
    path, _, _ = npz_checkpoint
    with pytest.raises(CheckpointError, match=r"llm/layers/attn/q_einsum/w: expected \(2, 4, 48, 16\), found"):
        open_checkpoint(path, tiny_config("mq_nh_ne_d"))


def test_npz_that_is_not_a_zip_of_arrays(tmp_path):
    with zipfile.ZipFile(tmp_path / "text.npz", "w") as zf:
        zf.writestr("params/a.npy", b"not an array")
    with pytest.raises(CheckpointError, match=r"text\.npz: not a readable \.npz"):
        open_checkpoint(tmp_path / "text.npz")


def test_directory_that_is_not_paligemma(tmp_path):
    with pytest.raises(CheckpointError, match=r"not a Hugging Face PaliGemma directory \(no config\.json\)"):
        open_checkpoint(tmp_path)
    (tmp_path / "config.json").write_text(json.dumps({"model_type": "llama", "hidden_size": 8}))
    with pytest.raises(CheckpointError, match=r"not a PaliGemma config \(model_type 'llama'\)"):
        open_checkpoint(tmp_path)
    with pytest.raises(CheckpointError, match="no such file or directory"):
        open_checkpoint(tmp_path / "missing")


def test_paligemma_2_is_refused(tmp_path):
    (tmp_path / "config.json").write_text(json.dumps({"model_type": "paligemma", "text_config": {
        "model_type": "gemma2"}}))
    with pytest.raises(CheckpointError, match="text model 'gemma2'"):
        open_checkpoint(tmp_path)


@pytest.fixture(scope="module")
def hf_dir(tmp_path_factory):
    config = tiny_config("gqa")
    path = save_hf(random_params(config), config, tmp_path_factory.mktemp("hf") / "tiny")
    return path, config


def test_hf_directory_without_weights(hf_dir, tmp_path):
    path, _ = hf_dir
    (tmp_path / "config.json").write_text((path / "config.json").read_text())
    with pytest.raises(CheckpointError, match=r"no model\.safetensors or model\.safetensors\.index\.json"):
        open_checkpoint(tmp_path)


def test_hf_directory_with_missing_and_unexpected_tensors(hf_dir, tmp_path):
    path, _ = hf_dir
    tensors = load_file(path / "model.safetensors")
    del tensors["language_model.model.layers.1.mlp.up_proj.weight"]
    tensors["language_model.model.layers.2.mlp.up_proj.weight"] = np.zeros((64, 32), np.float32)
    (tmp_path / "config.json").write_text((path / "config.json").read_text())
    save_file(tensors, tmp_path / "model.safetensors")
    with pytest.raises(CheckpointError) as e:
        open_checkpoint(tmp_path)
    message = str(e.value)
    assert "missing key(s)" in message and "language_model.model.layers.1.mlp.up_proj.weight (64, 32)" in message
    assert "unexpected key(s)" in message and "language_model.model.layers.2.mlp.up_proj.weight" in message


def test_hf_truncated_safetensors(hf_dir, tmp_path):
    path, _ = hf_dir
    (tmp_path / "config.json").write_text((path / "config.json").read_text())
    data = (path / "model.safetensors").read_bytes()
    (tmp_path / "model.safetensors").write_bytes(data[: len(data) // 3])
    with pytest.raises(CheckpointError, match=r"model\.safetensors: not a readable safetensors file"):
        open_checkpoint(tmp_path)


def test_hf_untied_output_head(hf_dir, tmp_path):
    path, _ = hf_dir
    tensors = load_file(path / "model.safetensors")
    tensors["lm_head.weight"] = tensors["language_model.model.embed_tokens.weight"] + 1.0
    (tmp_path / "config.json").write_text((path / "config.json").read_text())
    save_file(tensors, tmp_path / "model.safetensors")
    with pytest.raises(CheckpointError, match=r"output head .*lm_head\.weight .* differs from the embedding"):
        open_checkpoint(tmp_path).params()


def test_hf_config_disagreeing_with_the_given_config(hf_dir):
    path, _ = hf_dir
    with pytest.raises(CheckpointError, match="checkpoint's config differs from the given one: text"):
        open_checkpoint(path, tiny_config("mha_qkv"))


def test_tokenizer_without_paligemma_special_ids(tmp_path):
    # sentencepiece's defaults: unk 0, bos 1, eos 2, no pad.
    import sentencepiece as spm

    spm.SentencePieceTrainer.Train(sentence_iterator=iter(CORPUS), model_prefix=str(tmp_path / "plain"),
                                   vocab_size=120, model_type="bpe")
    with pytest.raises(CheckpointError, match=r"plain\.model: special ids .* PaliGemma expects"):
        write_tokenizer(tmp_path / "plain.model", VocabLayout(base_size=120), tmp_path / "out")


def test_tokenizer_whose_size_is_not_the_base_vocabulary(spm_model_path, tmp_path):
    with pytest.raises(CheckpointError, match="has 300 pieces but the model's base vocabulary has 320 rows"):
        write_tokenizer(spm_model_path, VocabLayout(base_size=320, num_action_tokens=4), tmp_path / "out")


def test_export_with_action_tokens_needs_the_action_tokenizer(tmp_path):
    config = tiny_config("gqa", num_action_tokens=8)
    with pytest.raises(CheckpointError, match="8 action tokens needs its action tokenizer"):
        save_hf(random_params(config), config, tmp_path / "hf")


def test_params_that_do_not_match_the_config_are_not_written(tmp_path):
    config = tiny_config("gqa")
    params = random_params(tiny_config("mha_qkv"))
    with pytest.raises(CheckpointError, match="params: the checkpoint does not match the model config"):
        save_hf(params, config, tmp_path / "hf")
