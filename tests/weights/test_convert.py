"""The conversion CLI both ways, sharded and bfloat16 files, and the exported HF directory's extras."""

from __future__ import annotations

import json

import ml_dtypes
import numpy as np
import pytest

from cast_jax import cli, convert
from cast_jax.tokenizers.action import BinActionTokenizer
from cast_jax.weights import open_checkpoint, save_hf, save_npz
from cast_jax.weights.tree import flatten
from tests.weights.helpers import hf_logits, load_hf, our_logits, padded_batch, random_params, tiny_config


def _run(*args: str) -> int:
    return cli.run(convert.main, args)  # as `python -m cast_jax.convert` runs it: bad input is exit code 2


def test_npz_to_hf_to_npz_with_action_tokens(npz_checkpoint, spm_model_path, tmp_path, capsys):
    path, _, params = npz_checkpoint
    hf_dir, back = tmp_path / "hf", tmp_path / "back.npz"
    assert _run(f"--src={path}", f"--dst={hf_dir}", "--num_action_tokens=16", f"--tokenizer={spm_model_path}",
                "--base_vocab_size=300", "--action_horizon=4", "--action_dim=2") == 0
    err = capsys.readouterr().err
    assert "embedding rows [300, 384) initialized from the statistics of the 300 pretrained rows" in err
    assert "writing hf" in err  # the progress bar

    config = json.loads((hf_dir / "config.json").read_text())
    assert config["vocab_size"] == config["text_config"]["vocab_size"] == 384
    assert config["image_token_index"] == 300
    bins = BinActionTokenizer.load(hf_dir / "action_tokenizer.json")
    assert bins == BinActionTokenizer(num_bins=16, horizon=4, action_dim=2, first_token_id=301)
    assert {"tokenizer.json", "tokenizer_config.json", "tokenizer.model"} <= {p.name for p in hf_dir.iterdir()}

    # Back to big_vision: the action tokenizer is read from the directory, the rows survive exactly.
    assert _run(f"--src={hf_dir}", f"--dst={back}") == 0
    restored = open_checkpoint(back, tiny_config("gqa", num_action_tokens=16))
    assert restored.notes == ()
    via_hf = flatten(open_checkpoint(hf_dir).params())
    for key, value in flatten(restored.params()).items():
        np.testing.assert_array_equal(value, via_hf[key], err_msg=key)
    for key, value in flatten(params).items():
        if key != "llm/embedder/input_embedding":
            np.testing.assert_array_equal(via_hf[key], value, err_msg=key)
    np.testing.assert_array_equal(via_hf["llm/embedder/input_embedding"][:300],
                                  params["llm"]["embedder"]["input_embedding"])


def test_cli_errors_are_reported_not_raised(npz_checkpoint, tmp_path, capsys):
    path, _, _ = npz_checkpoint
    assert _run(f"--src={tmp_path}", f"--dst={tmp_path / 'x.npz'}") == 2
    assert "no config.json" in capsys.readouterr().err
    assert _run(f"--src={path}", f"--dst={tmp_path / 'hf'}", "--num_action_tokens=8", "--base_vocab_size=300") == 2
    assert "pass --action_horizon and --action_dim" in capsys.readouterr().err


def test_bfloat16_npz_is_read_from_its_void_dtype(npz_checkpoint, tmp_path):
    path, config, params = npz_checkpoint
    assert _run(f"--src={path}", f"--dst={tmp_path / 'bf16.npz'}", "--dtype=bfloat16") == 0
    with np.load(tmp_path / "bf16.npz") as raw:  # how numpy stores bfloat16: 2-byte void
        assert raw["params/llm/final_norm/scale"].dtype == np.dtype("V2")
    loaded = flatten(open_checkpoint(tmp_path / "bf16.npz", config).params())
    for key, value in flatten(params).items():
        assert loaded[key].dtype == ml_dtypes.bfloat16, key
        np.testing.assert_array_equal(loaded[key], value.astype(ml_dtypes.bfloat16), err_msg=key)


@pytest.mark.parity
def test_sharded_bfloat16_export_loads_in_transformers(tmp_path):
    config = tiny_config("mq_nh_ne_d")
    params = random_params(config, seed=5)
    save_npz(params, config, tmp_path / "src.npz")
    dst = tmp_path / "hf"
    assert _run(f"--src={tmp_path / 'src.npz'}", f"--dst={dst}", "--base_vocab_size=300", "--dtype=bfloat16",
                "--max_shard_gb=0.00002") == 0  # about 21 kB per shard
    index = json.loads((dst / "model.safetensors.index.json").read_text())
    shards = sorted(set(index["weight_map"].values()))
    assert len(shards) > 3 and all((dst / s).is_file() for s in shards)
    assert not (dst / "model.safetensors").exists()

    from safetensors import safe_open

    assert json.loads((dst / "config.json").read_text())["dtype"] == "bfloat16"
    with safe_open(dst / shards[0], framework="np") as f:
        assert {f.get_slice(k).get_dtype() for k in f.keys()} == {"BF16"}  # noqa: SIM118
    ours = open_checkpoint(dst)  # sharded reading
    assert flatten(ours.params())["llm/final_norm/scale"].dtype == ml_dtypes.bfloat16
    # The bfloat16 weights, run in float32 on both sides (loading upcasts exactly), agree to float32 precision.
    model = load_hf(dst)
    f32 = ours.params("float32")
    batch = padded_batch(config)
    ref, got = hf_logits(model, config, batch), our_logits(config, f32, batch)
    assert np.max(np.abs(got - ref)[batch.input_mask]) <= 1e-4 * np.max(np.abs(ref)[batch.input_mask])


@pytest.mark.parity
def test_exported_tokenizer_matches_sentencepiece_and_the_layout(spm_model_path, tmp_path):
    import sentencepiece as spm
    from transformers import AutoTokenizer

    config = tiny_config("gqa", num_action_tokens=16)
    bins = BinActionTokenizer(num_bins=16, horizon=4, action_dim=2, first_token_id=config.vocab.first_action_id)
    save_hf(random_params(config), config, tmp_path / "hf", tokenizer=spm_model_path, action_tokenizer=bins)
    tokenizer = AutoTokenizer.from_pretrained(tmp_path / "hf")
    layout = config.vocab
    assert tokenizer.convert_tokens_to_ids("<image>") == layout.image_token_id
    assert tokenizer.convert_tokens_to_ids(layout.action_token_strings()) == list(layout.action_ids())
    assert (tokenizer.pad_token_id, tokenizer.eos_token_id, tokenizer.bos_token_id) == (0, 1, 2)
    sp = spm.SentencePieceProcessor(model_file=spm_model_path)
    for text in ["move to the blue garbage bin\n", "turn left at the end of the hallway", "  zebra é\n\nQ  x"]:
        assert tokenizer(text, add_special_tokens=False).input_ids == sp.encode(text), text
        assert tokenizer.decode(sp.encode(text)) == text
    assert tokenizer("move").input_ids[0] == 2  # BOS first, as Gemma's tokenizer does
    action_text = "".join(layout.action_token_strings()[i] for i in (0, 7, 15))
    assert tokenizer(action_text, add_special_tokens=False).input_ids == [301, 308, 316]
