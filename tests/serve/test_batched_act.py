"""The policies' batched act: one jitted call, each row bit for bit what `act` returns for that item alone."""

from __future__ import annotations

import io

import numpy as np
import pytest
from PIL import Image

from cast_jax.policies import batching

from .conftest import INSTRUCTIONS, context_frames, images


def test_buckets_are_powers_of_two():
    assert [batching.bucket(n) for n in (1, 2, 3, 4, 5, 9, 16)] == [1, 2, 4, 4, 8, 16, 16]
    with pytest.raises(ValueError):
        batching.bucket(0)


@pytest.mark.parametrize("n", [1, 6])
def test_vla_batch_equals_per_item_act(vla_policy, n):
    ims, ins = images(n), INSTRUCTIONS[:n]
    single = np.stack([vla_policy.act(im, t) for im, t in zip(ims, ins, strict=True)])
    batched = vla_policy.act_batch(ims, ins)
    assert batched.dtype == np.float32 and batched.shape == (n, 8, 2)
    np.testing.assert_array_equal(batched, single)
    tokens = vla_policy.act_tokens_batch(ims, ins)
    np.testing.assert_array_equal(tokens, np.stack([vla_policy.act_tokens(im, t) for im, t in zip(ims, ins,
                                                                                                strict=True)]))
    if n == 6:
        assert len(np.unique(tokens)) > 3  # varied outputs: the comparison means something


def test_vla_takes_encoded_frames_as_the_pipeline_decodes_them(vla_policy):
    frame = images(1)[0]
    png = io.BytesIO()
    Image.fromarray(frame).save(png, format="PNG")
    np.testing.assert_array_equal(vla_policy.preprocess_image(png.getvalue()), frame)
    np.testing.assert_array_equal(vla_policy.act_batch([png.getvalue()], ["stop"]), vla_policy.act_batch([frame],
                                                                                                      ["stop"]))
    with pytest.raises(ValueError, match="do not decode as JPEG or PNG"):
        vla_policy.preprocess_image(b"not an image")


def test_atomic_batch_equals_per_item_act(atomic_policy):
    n = 3
    obs = context_frames(atomic_policy, n)
    commands = ["turn left", "stop", "adjust right"]
    seeds = [7 * i + 1 for i in range(n)]
    masks = [np.array([i % 2 == 0, True]) for i in range(n)]
    single = np.stack([atomic_policy.act(o, c, seed=s, image_mask=m)
                       for o, c, s, m in zip(obs, commands, seeds, masks, strict=True)])
    batched = atomic_policy.act_batch(obs, commands, seeds, masks)
    np.testing.assert_array_equal(batched, single)
    # The vectorized call is the same draw, up to float rounding.
    np.testing.assert_allclose(atomic_policy.act_batch(obs, commands, seeds, masks, exact=False), single, atol=1e-4)
    # act's defaults (seed 0, every frame real) are the batch's defaults.
    np.testing.assert_array_equal(atomic_policy.act_batch(obs[:1], commands[:1])[0], atomic_policy.act(obs[0],
                                                                                                   commands[0]))


def test_atomic_batch_rejects_bad_observations(atomic_policy):
    obs = context_frames(atomic_policy, 2)
    with pytest.raises(ValueError, match="images: expected uint8"):
        atomic_policy.act_batch([obs[0], obs[1][:, :16]], ["stop", "stop"])
    with pytest.raises(ValueError, match="image_mask"):
        atomic_policy.act_batch(obs, ["stop", "stop"], image_masks=[None, np.array([True, False])])
