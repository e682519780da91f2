import dataclasses

import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from cast_jax.tokenizers import BinActionTokenizer, VocabLayout

TOK = BinActionTokenizer(num_bins=128, horizon=8, action_dim=2, first_token_id=VocabLayout(num_action_tokens=128)
                         .first_action_id)

chunks = hnp.arrays(np.float32, (8, 2), elements=st.floats(-3, 3, width=32))


@given(chunks)
@settings(max_examples=100, deadline=None)
def test_round_trip_within_half_a_bin(actions):
    tokens = TOK.encode(actions)
    decoded, valid = TOK.decode(tokens)
    assert valid.all()
    assert np.all((tokens >= TOK.first_token_id) & (tokens < TOK.first_token_id + 128))
    assert np.abs(decoded - np.clip(actions, -1, 1)).max() <= TOK.bin_width / 2 + 1e-6


@given(st.floats(-2, 2), st.floats(-2, 2))
def test_encoding_is_monotone(a, b):
    lo, hi = sorted([a, b])
    t = TOK.encode(np.array([[[lo, hi]] * 8], np.float32))[0]
    assert t[0] <= t[1]


def test_step_major_order_and_edges():
    actions = np.zeros((8, 2), np.float32)
    actions[0] = [-1.0, 1.0]  # both range ends stay inside the bins
    actions[1] = [5.0, -5.0]  # clipped
    t = TOK.encode(actions) - TOK.first_token_id
    assert list(t[:4]) == [0, 127, 127, 0]  # [x0, y0, x1, y1]
    assert TOK.encode(actions[None]).shape == (1, 16)


REVERSED = dataclasses.replace(TOK, order="reverse_step_major")


def test_reverse_order_puts_the_last_step_first():
    actions = np.zeros((8, 2), np.float32)
    actions[7] = [-1.0, 1.0]
    t = REVERSED.encode(actions) - TOK.first_token_id
    assert list(t[:2]) == [0, 127]  # [x7, y7, x6, ...]
    np.testing.assert_array_equal(REVERSED.encode(actions), TOK.encode(actions[::-1].copy()))


@given(chunks)
@settings(max_examples=50, deadline=None)
def test_both_orders_decode_to_the_same_chunk(actions):
    for tok in (TOK, REVERSED):
        decoded, _ = tok.decode(tok.encode(actions))
        np.testing.assert_array_equal(decoded, TOK.decode(TOK.encode(actions))[0])
        decoded_jax, _ = tok.decode(jnp.asarray(tok.encode(actions)))
        np.testing.assert_array_equal(np.asarray(decoded_jax), decoded)


def test_order_is_serialized_and_checked(tmp_path):
    REVERSED.save(tmp_path / "r.json")
    assert BinActionTokenizer.load(tmp_path / "r.json") == REVERSED
    with pytest.raises(ValueError, match="unknown action token order 'sideways'"):
        dataclasses.replace(TOK, order="sideways")


def test_numpy_and_jax_agree():
    a = np.random.default_rng(0).uniform(-1.5, 1.5, (4, 8, 2)).astype(np.float32)
    np.testing.assert_array_equal(np.asarray(TOK.encode(jnp.asarray(a))), TOK.encode(a))
    d_np, v_np = TOK.decode(TOK.encode(a))
    d_jx, v_jx = TOK.decode(jnp.asarray(TOK.encode(a)))
    np.testing.assert_allclose(np.asarray(d_jx), d_np)
    np.testing.assert_array_equal(np.asarray(v_jx), v_np)


def test_non_action_tokens_are_invalid_never_zero():
    tokens = TOK.encode(np.zeros((8, 2), np.float32))
    tokens[3] = 1  # EOS
    tokens[5] = TOK.first_token_id + 128  # one past the last bin
    decoded, valid = TOK.decode(tokens)
    assert not valid.reshape(-1)[3] and not valid.reshape(-1)[5]
    assert np.isnan(decoded.reshape(-1)[[3, 5]]).all()
    assert valid.sum() == 14


def test_shape_errors_and_serialization(tmp_path):
    with pytest.raises(ValueError, match=r"\(8, 2\)"):
        TOK.encode(np.zeros((7, 2)))
    with pytest.raises(ValueError, match="16 action tokens"):
        TOK.decode(np.zeros(15, np.int32))
    TOK.save(tmp_path / "a.json")
    assert BinActionTokenizer.load(tmp_path / "a.json") == TOK
    with pytest.raises(ValueError, match="num_bins"):
        BinActionTokenizer(1, 8, 2, 0)


@given(st.integers(8, 300_000), st.integers(0, 2048))
def test_vocab_layout(base, n):
    layout = VocabLayout(base_size=max(base, 200), num_action_tokens=n)
    assert layout.image_token_id == layout.base_size
    if n == 0:
        assert layout.num_rows == layout.base_size
    else:
        assert layout.num_rows % 128 == 0
        assert layout.first_action_id + n <= layout.num_rows < layout.first_action_id + n + 128
        assert len(set(layout.action_token_strings())) == n


def test_paligemma_vocab_numbers():
    assert VocabLayout(num_action_tokens=128).num_rows == 257_408
    assert VocabLayout(num_action_tokens=128).first_action_id == 257_153
    assert VocabLayout().num_rows == 257_152
