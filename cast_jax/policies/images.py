"""Encoded frames as serving receives them, decoded by the input pipeline's own op (what training decoded)."""

from __future__ import annotations

import numpy as np


def decode_frame(encoded: bytes, size: tuple[int, int]) -> np.ndarray:
    """JPEG/PNG bytes -> uint8 [h, w, 3] at `size` (bilinear when the stored size differs), by
    `cast_jax.data.frames.decode_resize`; ValueError when the bytes are not an image."""
    import tensorflow as tf  # deferred: only encoded frames need it

    from cast_jax.data.frames import decode_resize

    try:
        return decode_resize(tf.constant(encoded), tf.constant(True), size).numpy()
    except tf.errors.InvalidArgumentError as err:
        first = (err.message or "").splitlines()[0] if err.message else "undecodable"
        raise ValueError(f"the image bytes do not decode as JPEG or PNG ({first})") from None
