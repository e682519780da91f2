"""The wire format alone: openpi-client's msgpack-numpy encoding, strict decoding, request checks, a light client."""

from __future__ import annotations

import subprocess
import sys

import msgpack
import numpy as np
import pytest

from cast_jax.serving.protocol import Limits, ProtocolError, packb, parse_request, unpackb


def test_arrays_round_trip_in_openpi_layout():
    message = {"a": np.arange(6, dtype=np.float32).reshape(2, 3), "b": np.uint8(7), "s": "x", "m": np.ones(2, bool)}
    data = packb(message)
    raw = msgpack.unpackb(data)
    assert raw["a"] == {b"__ndarray__": True, b"data": message["a"].tobytes(), b"dtype": "<f4", b"shape": [2, 3]}
    back = unpackb(data)
    np.testing.assert_array_equal(back["a"], message["a"])
    assert back["b"] == 7 and back["b"].dtype == np.uint8 and back["m"].dtype == np.bool_


@pytest.mark.parametrize(("data", "problem"), [
    (b"\xc1", "not a valid msgpack message"),
    (msgpack.packb({"a": 1})[:-1], "not a valid msgpack message"),
    (msgpack.packb(1) + b"\x01", "extra bytes"),
    (b"\xa2\xff\xfe", "not valid UTF-8"),
    (msgpack.packb({b"__ndarray__": True, b"data": b"\0" * 8, b"dtype": "|O", b"shape": [1]}), "not allowed"),
    (msgpack.packb({b"__ndarray__": True, b"data": b"\0" * 3, b"dtype": "<f4", b"shape": [1]}), "needs 4 bytes"),
    (msgpack.packb({b"__ndarray__": True, b"data": b"", b"dtype": "zz", b"shape": [0]}), "unknown dtype"),
    (msgpack.packb({b"__ndarray__": True, b"data": b"", b"dtype": "<f4", b"shape": [-1]}), "non-negative"),
])
def test_malformed_bytes_are_named(data, problem):
    with pytest.raises(ProtocolError, match=problem):
        unpackb(data)


IMAGE = np.zeros((8, 8, 3), np.uint8)


@pytest.mark.parametrize(("message", "problem"), [
    ([1, 2], "must be a map"),
    ({"instruction": "stop"}, "missing field 'image'"),
    ({"image": IMAGE}, "missing field 'instruction'"),
    ({"image": IMAGE.astype(np.float32), "instruction": "stop"}, "expected dtype uint8"),
    ({"image": IMAGE[..., 0], "instruction": "stop"}, r"expected shape \[H, W, 3\]"),
    ({"image": np.zeros((4097, 2, 3), np.uint8), "instruction": "stop"}, "each side must lie"),
    ({"image": "a path", "instruction": "stop"}, "expected a uint8 array or JPEG/PNG bytes"),
    ({"image": IMAGE, "instruction": b"\xff\xfe"}, "not valid UTF-8"),
    ({"image": IMAGE, "instruction": 3}, "expected a string"),
    ({"image": IMAGE, "instruction": "x" * 2000}, "2000 bytes; at most 1024"),
    ({"image": IMAGE, "instruction": "stop", "seed": -1}, "seed"),
    ({"image": IMAGE, "instruction": "stop", "image_mask": np.ones(2, np.uint8)}, "image_mask"),
])
def test_bad_requests_are_named(message, problem):
    with pytest.raises(ProtocolError, match=problem):
        parse_request(message, Limits())


def test_openpi_field_names_are_accepted():
    request = parse_request({"observation/image": IMAGE, "prompt": "stop", "observation/state": np.zeros(3)}, Limits())
    assert request.instruction == "stop" and request.image.shape == (8, 8, 3) and request.seed == 0


def test_importing_the_client_imports_neither_jax_nor_tensorflow():
    code = ("import sys, cast_jax.client, cast_jax.serving.protocol\n"
            "heavy = sorted(m for m in sys.modules if m.split('.')[0] in ('jax', 'jaxlib', 'tensorflow', 'flax'))\n"
            "assert not heavy, heavy\n")
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)
