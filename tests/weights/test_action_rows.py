"""New embedding rows for action tokens: drawn from the pretrained rows' statistics, distinct, reported."""

from __future__ import annotations

import numpy as np
import pytest

from cast_jax.tokenizers.vocab import VocabLayout
from cast_jax.weights import CheckpointError, open_checkpoint
from cast_jax.weights.action_rows import extend_rows, row_statistics
from tests.weights.helpers import tiny_config


def test_row_statistics_match_numpy():
    table = np.random.default_rng(0).normal(size=(40_000, 3)).astype(np.float32) * [1.0, 2.0, 0.5] + [0, 3, -1]
    mean, std = row_statistics(table, 30_000)  # spans several chunks
    np.testing.assert_allclose(mean, table[:30_000].mean(0), rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(std, table[:30_000].std(0), rtol=1e-5)


def test_extend_rows_keeps_old_rows_and_matches_their_statistics():
    rng = np.random.default_rng(1)
    table = (rng.normal(size=(2000, 16)) * np.linspace(0.1, 2.0, 16) + np.linspace(-1, 1, 16)).astype(np.float32)
    out = extend_rows(table, 6000, stat_rows=2000, seed=0)
    assert out.shape == (6000, 16) and out.dtype == np.float32
    np.testing.assert_array_equal(out[:2000], table)
    new = out[2000:]
    np.testing.assert_allclose(new.mean(0), table.mean(0), atol=0.06)
    np.testing.assert_allclose(new.std(0), table.std(0), rtol=0.06)
    assert len(np.unique(new, axis=0)) == len(new)  # not all identical
    np.testing.assert_array_equal(extend_rows(table, 6000, stat_rows=2000, seed=0), out)  # reproducible
    assert not np.array_equal(extend_rows(table, 6000, stat_rows=2000, seed=1)[2000:], new)


def test_open_npz_with_action_tokens_fills_and_reports_the_new_rows(npz_checkpoint):
    path, _, params = npz_checkpoint
    target = tiny_config("gqa", num_action_tokens=16)
    assert target.vocab.num_rows == 384  # 300 base + <image> + 16, padded to a multiple of 128
    checkpoint = open_checkpoint(path, target)
    (note,) = checkpoint.notes
    assert "[300, 384)" in note and "16 action tokens" in note
    table = checkpoint.params()["llm"]["embedder"]["input_embedding"]
    old = params["llm"]["embedder"]["input_embedding"]
    np.testing.assert_array_equal(table[:300], old)
    actions = table[target.vocab.first_action_id:][:16]
    assert len(np.unique(actions, axis=0)) == 16
    np.testing.assert_allclose(table[300:].std(0).mean(), old.std(0).mean(), rtol=0.2)


def test_a_vocabulary_smaller_than_the_checkpoint_is_an_error(npz_checkpoint, tmp_path):
    path, config, _ = npz_checkpoint
    big = open_checkpoint(path, tiny_config("gqa", num_action_tokens=16))
    from cast_jax.weights import big_vision

    bigger = big_vision.write_npz(big.tensors, tmp_path / "with_actions.npz")
    with pytest.raises(CheckpointError, match=r"vocabulary is smaller than the checkpoint's.* 384 token rows"):
        open_checkpoint(bigger, config)


def test_a_base_vocabulary_larger_than_the_checkpoint_is_an_error(npz_checkpoint):
    path, config, _ = npz_checkpoint
    import dataclasses

    wider = dataclasses.replace(config, vocab=VocabLayout(base_size=320, num_action_tokens=8))
    with pytest.raises(CheckpointError, match="fewer than the base vocabulary of 320"):
        open_checkpoint(path, wider)
