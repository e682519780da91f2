"""The atomic policy network: shapes, per-sample independence, the (batch, time) layout, input checks."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cast_jax.models import atomic, diffusion
from cast_jax.models.efficientnet import DepthwiseConv, EfficientNet, EfficientNetConfig, PointwiseConv

from .conftest import tiny_model_config


def random_inputs(config, batch, seed=0):
    rng = np.random.default_rng(seed)
    images = rng.integers(0, 256, (batch, config.context, *config.input_size, 3), dtype=np.uint8)
    commands = [config.commands[i % len(config.commands)] for i in range(batch)]
    return images, atomic.encode_commands(commands, config)


def context_of(config, params, images, command):
    model = atomic.AtomicPolicyNet(config)
    return model.apply({"params": params}, atomic.preprocess_images(jnp.asarray(images), config), jnp.asarray(command),
                       method=atomic.AtomicPolicyNet.encode)


def test_efficientnet_b0_and_b2_sizes():
    count = lambda cfg: sum(x.size for x in jax.tree.leaves(jax.eval_shape(
        lambda: EfficientNet(cfg).init(jax.random.key(0), jnp.zeros((1, 64, 64, 3))))))
    b0, b2 = count(EfficientNetConfig.named("b0")), count(EfficientNetConfig.named("b2"))
    # B0 has about 4.0M parameters without its ImageNet classifier (4.0M with BatchNorm); B2 about 7.7M.
    assert 3.5e6 < b0 < 4.5e6 and 7.0e6 < b2 < 8.5e6
    out = jax.eval_shape(lambda: EfficientNet(EfficientNetConfig.named("b0")).init_with_output(
        jax.random.key(0), jnp.zeros((3, 96, 96, 3)))[0])
    assert out.shape == (3, 1280)


@pytest.mark.parametrize("shape, kernel, stride", [((3, 16, 16, 8), 3, 1), ((2, 9, 7, 16), 3, 2),
                                                    ((2, 8, 8, 6), 5, 2), ((2, 2, 2, 12), 5, 1), ((1, 3, 5, 4), 5, 2)])
def test_depthwise_conv_is_the_grouped_convolution(shape, kernel, stride):
    # The shifted-taps depthwise convolution (and its custom gradient) is nn.Conv with one group per channel:
    # the same parameters from the same key, the same outputs and gradients up to float rounding.
    import flax.linen as nn

    x = jax.random.normal(jax.random.key(0), shape)
    taps = DepthwiseConv(kernel, stride)
    grouped = nn.Conv(shape[-1], (kernel, kernel), strides=stride, feature_group_count=shape[-1], use_bias=False)
    params = taps.init(jax.random.key(1), x)["params"]
    jax.tree.map(np.testing.assert_array_equal, params, grouped.init(jax.random.key(1), x)["params"])
    target = jax.random.normal(jax.random.key(2), jax.eval_shape(lambda: grouped.apply({"params": params}, x)).shape)
    loss = lambda module: lambda p, x: jnp.sum((module.apply({"params": p}, x) - target) ** 2)
    np.testing.assert_allclose(taps.apply({"params": params}, x), grouped.apply({"params": params}, x),
                               rtol=1e-5, atol=1e-5)
    got = jax.jit(jax.grad(loss(taps), argnums=(0, 1)))(params, x)
    want = jax.grad(loss(grouped), argnums=(0, 1))(params, x)
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-4), got, want)


@pytest.mark.parametrize("use_bias", [False, True])
def test_pointwise_conv_is_the_1x1_convolution(use_bias):
    import flax.linen as nn

    x = jax.random.normal(jax.random.key(0), (2, 5, 4, 6))
    ours, theirs = PointwiseConv(7, use_bias), nn.Conv(7, (1, 1), use_bias=use_bias)
    params = ours.init(jax.random.key(1), x)["params"]
    jax.tree.map(np.testing.assert_array_equal, params, theirs.init(jax.random.key(1), x)["params"])
    params = jax.tree.map(lambda p: p + 0.1, params)
    np.testing.assert_allclose(ours.apply({"params": params}, x), theirs.apply({"params": params}, x),
                               rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("length, kernel, stride, transpose", [(8, 5, 1, False), (4, 5, 1, False), (2, 5, 1, False),
                                                              (1, 5, 1, False), (8, 1, 1, False), (8, 3, 2, False),
                                                              (7, 3, 2, False), (4, 4, 2, True), (1, 4, 2, True),
                                                              (5, 3, 3, True)])
def test_temporal_conv_is_the_convolution(length, kernel, stride, transpose):
    # The UNet's matmul convolution is nn.Conv / nn.ConvTranspose ("SAME"): the same parameters from the same key,
    # the same outputs and gradients up to float rounding.
    import flax.linen as nn

    x = jax.random.normal(jax.random.key(0), (3, length, 6))
    ours = atomic.TemporalConv(5, kernel, stride, transpose)
    theirs = (nn.ConvTranspose(5, (kernel,), strides=(stride,), padding="SAME") if transpose
              else nn.Conv(5, (kernel,), strides=stride, padding="SAME"))
    params = ours.init(jax.random.key(1), x)["params"]
    jax.tree.map(np.testing.assert_array_equal, params, theirs.init(jax.random.key(1), x)["params"])
    params = jax.tree.map(lambda p: p + 0.1, params)  # a nonzero bias
    want = theirs.apply({"params": params}, x)
    np.testing.assert_allclose(ours.apply({"params": params}, x), want, rtol=1e-5, atol=1e-5)
    target = jax.random.normal(jax.random.key(2), want.shape)
    loss = lambda module: lambda p, x: jnp.sum((module.apply({"params": p}, x) - target) ** 2)
    got = jax.jit(jax.grad(loss(ours), argnums=(0, 1)))(params, x)
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-4), got,
                 jax.grad(loss(theirs), argnums=(0, 1))(params, x))


@pytest.mark.parametrize("overrides", [{}, {"denoiser": "mlp"}, {"command_encoder": "text"}])
def test_batch_size_does_not_change_a_sample(overrides):
    config = tiny_model_config(**overrides)
    params = atomic.init_params(config, jax.random.key(1))
    images, command = random_inputs(config, 5)
    keys = jax.random.split(jax.random.key(7), 5)
    run = jax.jit(lambda i, c, k: atomic.sample_chunks(config, params, i, c, k, *diffusion.ddpm_timesteps(
        diffusion.squared_cosine_schedule(config.diffusion_steps))))
    full = np.asarray(run(images, command, keys))
    assert full.shape == (5, config.horizon, 2) and np.all(np.abs(full) <= 1.0)
    np.testing.assert_allclose(np.asarray(run(images[1:3], command[1:3], keys[1:3])), full[1:3], atol=1e-5)
    # Other samples' inputs do not leak into sample 0.
    changed = images.copy()
    changed[1:] = 255 - changed[1:]
    np.testing.assert_allclose(np.asarray(run(changed, command, keys))[0], full[0], atol=1e-5)


def test_frames_keep_their_sample_and_order(tiny_config, tiny_params):
    # Swapping two samples swaps their contexts; reversing one sample's frames changes only that sample.
    images, command = random_inputs(tiny_config, 3)
    base = np.asarray(context_of(tiny_config, tiny_params, images, command))
    swapped = np.asarray(context_of(tiny_config, tiny_params, images[[1, 0, 2]], command[[1, 0, 2]]))
    np.testing.assert_allclose(swapped, base[[1, 0, 2]], atol=1e-5)
    reversed_frames = images.copy()
    reversed_frames[2] = images[2, ::-1]
    out = np.asarray(context_of(tiny_config, tiny_params, reversed_frames, command))
    np.testing.assert_allclose(out[:2], base[:2], atol=1e-5)
    assert np.abs(out[2] - base[2]).max() > 1e-4  # frame order (time) is seen


def test_command_changes_the_context_unless_blind(tiny_config, tiny_params):
    images, _ = random_inputs(tiny_config, 1)
    left, right = (atomic.encode_commands([c], tiny_config) for c in ("turn left", "turn right"))
    a, b = (np.asarray(context_of(tiny_config, tiny_params, images, c)) for c in (left, right))
    assert np.abs(a - b).max() > 1e-4
    blind = tiny_model_config(use_command=False)
    blind_params = atomic.init_params(blind, jax.random.key(0))
    a, b = (np.asarray(context_of(blind, blind_params, images, c)) for c in (left, right))
    np.testing.assert_array_equal(a, b)


def test_preprocess_crops_resizes_and_normalizes():
    config = tiny_model_config(input_size=(48, 64), image_size=(24, 24), crop_aspect=1.0)
    images = np.zeros((1, 2, 48, 64, 3), np.uint8)
    images[..., 8:56, :] = 255  # the central 48 x 48 square is white, the side bands black
    out = np.asarray(atomic.preprocess_images(jnp.asarray(images), config))
    assert out.shape == (1, 2, 24, 24, 3)
    np.testing.assert_allclose(out[0, 0, 12, 12], (1 - np.array(atomic.IMAGENET_MEAN)) / atomic.IMAGENET_STD,
                               rtol=1e-5)
    np.testing.assert_allclose(out.std(axis=(2, 3)), 0.0, atol=1e-4)  # the black bands were cropped away


def test_bad_inputs_raise_clear_errors(tiny_config):
    with pytest.raises(ValueError, match="unknown atomic command 'jump'"):
        atomic.encode_commands(["turn left", "jump"], tiny_config)
    with pytest.raises(TypeError, match="sequence of strings"):
        atomic.encode_commands("stop", tiny_config)
    text = tiny_model_config(command_encoder="text")
    assert atomic.encode_commands(["pick up a spoon"], text).shape == (1, 16)
    with pytest.raises(ValueError, match=r"1\.\.16 UTF-8 bytes"):
        atomic.encode_commands(["put the carrot into the pot on the left"], text)
    with pytest.raises(ValueError, match="too few frames"):
        atomic.check_images(np.zeros((2, 1, 32, 32, 3), np.uint8), tiny_config)
    with pytest.raises(ValueError, match=r"expected uint8 \[B, 2, 32, 32, 3\]"):
        atomic.check_images(np.zeros((2, 2, 64, 64, 3), np.uint8), tiny_config)
    with pytest.raises(ValueError, match="divisible"):
        tiny_model_config(horizon=6, unet_dims=(16, 32, 64))
    with pytest.raises(ValueError, match="denoiser"):
        tiny_model_config(denoiser="transformer")
