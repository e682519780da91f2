import io

import numpy as np
import pytest
import sentencepiece as spm

from cast_jax.tokenizers import TextTokenizer, build_text_batch, build_text_sequence, vocab
from tests.conftest import CORPUS


def test_loads_with_paligemma_ids(spm_model_path):
    tok = TextTokenizer(spm_model_path)
    ids = tok.encode("move to the blue garbage bin")
    assert ids and all(i > vocab.UNK_ID for i in ids)
    assert tok.decode(ids) == "move to the blue garbage bin"
    assert tok.encode("\n") == [tok.newline_id]


def test_wrong_special_ids_are_rejected(tmp_path):
    model = io.BytesIO()
    spm.SentencePieceTrainer.Train(sentence_iterator=iter(CORPUS), model_writer=model, vocab_size=60,
                                   hard_vocab_limit=False)  # sentencepiece defaults: unk 0, bos 1, eos 2, no pad
    path = tmp_path / "default_ids.model"
    path.write_bytes(model.getvalue())
    with pytest.raises(ValueError, match="special ids"):
        TextTokenizer(path)


def test_missing_or_foreign_file(tmp_path):
    with pytest.raises(FileNotFoundError, match=r"nope\.model"):
        TextTokenizer(tmp_path / "nope.model")
    junk = tmp_path / "junk.model"
    junk.write_bytes(b"not a model")
    with pytest.raises(ValueError, match="not a sentencepiece model"):
        TextTokenizer(junk)


def test_prefix_suffix_layout():
    seq = build_text_sequence([11, 12, 13], [301, 302], max_prefix_len=6, max_suffix_len=4, newline_id=108)
    np.testing.assert_array_equal(seq["tokens"], [2, 11, 12, 13, 108, 301, 302, 1, 0, 0])
    np.testing.assert_array_equal(seq["input_mask"], [1] * 8 + [0] * 2)
    np.testing.assert_array_equal(seq["mask_ar"], [0] * 5 + [1] * 3 + [0] * 2)
    np.testing.assert_array_equal(seq["loss_mask"], seq["mask_ar"])
    assert seq["prefix_len"] == 5 and not seq["truncated"]


def test_inference_prefix_and_truncation():
    seq = build_text_sequence(list(range(10, 20)), None, max_prefix_len=6, newline_id=108)
    np.testing.assert_array_equal(seq["tokens"], [2, 10, 11, 12, 13, 108])
    assert seq["truncated"] and not seq["loss_mask"].any()
    with pytest.raises(ValueError, match="max_suffix_len"):
        build_text_sequence([1], [5, 6, 7], max_prefix_len=4, max_suffix_len=3, newline_id=108)


def test_batch_stacks_examples():
    batch = build_text_batch([[5], [5, 6, 7]], [[9], [9]], max_prefix_len=5, max_suffix_len=2, newline_id=4)
    assert batch["tokens"].shape == (2, 7) and batch["prefix_len"].tolist() == [3, 5]
    assert batch["tokens"][0, 2] == batch["tokens"][1, 4] == 4  # the given newline ends each prefix
