"""Schedule and sampler: exact on Gaussian data, deterministic per key, independent of the batch."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cast_jax.models import diffusion


def test_squared_cosine_schedule():
    sched = diffusion.squared_cosine_schedule(15)
    betas, abar = np.asarray(sched.betas), np.asarray(sched.alphas_cumprod)
    assert betas.shape == abar.shape == (15,)
    assert np.all(betas > 0) and np.all(betas <= 0.999) and np.all(np.diff(abar) < 0)
    f = lambda t: math.cos((t / 15 + 0.008) / 1.008 * math.pi / 2) ** 2
    np.testing.assert_allclose(abar[:-1], [f(t + 1) / f(0) for t in range(14)], rtol=1e-5)
    assert abar[-1] < 1e-3  # the last step is (almost) pure noise
    with pytest.raises(ValueError):
        diffusion.squared_cosine_schedule(0)


def test_timesteps():
    sched = diffusion.squared_cosine_schedule(15)
    steps, eta = diffusion.ddpm_timesteps(sched)
    assert steps.tolist() == list(range(14, -1, -1)) and eta == 1.0
    steps, eta = diffusion.ddim_timesteps(sched, 5)
    assert steps[0] == 14 and steps[-1] == 0 and len(steps) == 5 and np.all(np.diff(steps) < 0) and eta == 0.0
    for bad in (0, 16):
        with pytest.raises(ValueError, match="num_steps"):
            diffusion.ddim_timesteps(sched, bad)
    with pytest.raises(ValueError, match="decreasing"):
        diffusion.sample(lambda x, t: x, sched, jax.random.split(jax.random.key(0), 2), (2,), np.array([0, 3]), 0.0)


def gaussian_denoiser(sched: diffusion.Schedule, mean: float, std: float) -> diffusion.Denoiser:
    """The exact E[noise | x_t] when the data are N(mean, std^2) per coordinate."""

    def denoise(x, t):
        abar = sched.alphas_cumprod[t][:, None, None]
        return jnp.sqrt(1 - abar) * (x - jnp.sqrt(abar) * mean) / (abar * std**2 + 1 - abar)

    return denoise


@pytest.mark.parametrize("method,num_steps", [("ddpm", 1000), ("ddim", 1000), ("ddim", 100), ("ddpm", 15)])
def test_sampler_recovers_gaussian_data(method, num_steps):
    # With the exact denoiser the samplers converge to the data distribution as the step count grows; at
    # 15 steps the mean is still exact but the spread is under-estimated (fixed-small posterior variance).
    sched = diffusion.squared_cosine_schedule(1000 if method == "ddim" else num_steps)
    if method == "ddpm":
        timesteps, eta = diffusion.ddpm_timesteps(sched)
    else:
        timesteps, eta = diffusion.ddim_timesteps(sched, num_steps)
    keys = jax.random.split(jax.random.key(1), 4096)
    mean, std = 0.3, 0.2
    x = diffusion.sample(gaussian_denoiser(sched, mean, std), sched, keys, (4, 2), timesteps, eta, clip=None)
    assert x.shape == (4096, 4, 2)
    assert float(x.mean()) == pytest.approx(mean, abs=0.01)
    if num_steps >= 100:
        assert float(x.std()) == pytest.approx(std, rel=0.05)
    else:
        assert 0.5 * std < float(x.std()) < std


def test_clip_bounds_the_result():
    sched = diffusion.squared_cosine_schedule(15)
    keys = jax.random.split(jax.random.key(2), 64)
    x = diffusion.sample(gaussian_denoiser(sched, 3.0, 0.1), sched, keys, (3, 2), *diffusion.ddim_timesteps(sched, 4))
    np.testing.assert_allclose(np.asarray(x), 1.0, atol=1e-5)


def test_same_keys_same_samples_and_batch_invariance():
    sched = diffusion.squared_cosine_schedule(15)
    denoise = lambda x, t: 0.5 * x + 0.01 * t[:, None, None]  # acts per sample
    run = jax.jit(lambda keys: diffusion.sample(denoise, sched, keys, (8, 2), *diffusion.ddpm_timesteps(sched)))
    keys = jax.random.split(jax.random.key(3), 8)
    a, b = np.asarray(run(keys)), np.asarray(run(keys))
    np.testing.assert_array_equal(a, b)
    np.testing.assert_allclose(np.asarray(run(keys[:3])), a[:3], atol=1e-6)
    other = np.asarray(run(jax.random.split(jax.random.key(4), 8)))
    assert np.abs(other - a).max() > 0.1
