"""Gaussian diffusion for action chunks: the squared-cosine schedule, the noising rule and one sampler.

Epsilon prediction throughout. The sampler is DDIM's update with a noise scale `eta`; with every
training timestep and eta = 1 it *is* ancestral DDPM sampling (posterior variance "fixed small"), so
DDPM and DDIM share one loop (`ddpm_timesteps` / `ddim_timesteps` only pick the steps and eta).

Randomness is per sample: every sample draws its noise from its own key, so a sample depends on its
key and its own conditioning only, never on the batch it is drawn in.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

# (x_t [B, *event], t [B] int32) -> predicted noise [B, *event].
Denoiser = Callable[[jax.Array, jax.Array], jax.Array]


class Schedule(NamedTuple):
    """Noise schedule over T training timesteps; each field is [T] float32."""

    betas: jax.Array
    alphas_cumprod: jax.Array

    @property
    def num_steps(self) -> int:
        return self.betas.shape[0]


def squared_cosine_schedule(num_steps: int, s: float = 0.008, max_beta: float = 0.999) -> Schedule:
    """Nichol & Dhariwal's cosine schedule: alpha_bar(t) = cos^2(((t / T) + s) / (1 + s) * pi / 2)."""
    if num_steps < 1:
        raise ValueError(f"num_steps must be >= 1, got {num_steps}")
    t = np.arange(num_steps + 1, dtype=np.float64) / num_steps
    alpha_bar = np.cos((t + s) / (1 + s) * math.pi / 2) ** 2
    betas = np.minimum(1 - alpha_bar[1:] / alpha_bar[:-1], max_beta)
    return Schedule(jnp.asarray(betas, jnp.float32), jnp.asarray(np.cumprod(1 - betas), jnp.float32))


def add_noise(schedule: Schedule, x0: jax.Array, noise: jax.Array, t: jax.Array) -> jax.Array:
    """q(x_t | x_0): x0, noise [B, ...], t [B] int -> x_t [B, ...]."""
    abar = schedule.alphas_cumprod[t].reshape((-1,) + (1,) * (x0.ndim - 1))
    return jnp.sqrt(abar) * x0 + jnp.sqrt(1 - abar) * noise


def ddpm_timesteps(schedule: Schedule) -> tuple[np.ndarray, float]:
    """Every training timestep, T-1 .. 0, with eta = 1: ancestral DDPM sampling."""
    return np.arange(schedule.num_steps - 1, -1, -1), 1.0


def ddim_timesteps(schedule: Schedule, num_steps: int, eta: float = 0.0) -> tuple[np.ndarray, float]:
    """`num_steps` timesteps evenly spaced from T-1 down to 0 (both included), with DDIM's eta."""
    if not 1 <= num_steps <= schedule.num_steps:
        raise ValueError(f"DDIM needs 1 <= num_steps <= {schedule.num_steps} (training timesteps), got {num_steps}")
    steps = np.unique(np.round(np.linspace(0, schedule.num_steps - 1, num_steps)).astype(np.int64))[::-1]
    return steps, eta


SAMPLERS = ("ddpm", "ddim")


def sampler_timesteps(schedule: Schedule, method: str, ddim_steps: int = 5, eta: float = 0.0
                      ) -> tuple[np.ndarray, float]:
    """(timesteps, eta) of a sampler by name: "ddpm" (every step, ancestral) or "ddim" (`ddim_steps`, `eta`)."""
    if method == "ddpm":
        return ddpm_timesteps(schedule)
    if method == "ddim":
        return ddim_timesteps(schedule, ddim_steps, eta)
    raise ValueError(f"sampler method {method!r}: expected one of {SAMPLERS}")


def sample(
    denoise: Denoiser,
    schedule: Schedule,
    keys: jax.Array,
    event_shape: tuple[int, ...],
    timesteps: np.ndarray,
    eta: float,
    clip: float | None = 1.0,
) -> jax.Array:
    """Draws x_0 by denoising from pure noise along `timesteps` (decreasing), inside one `lax.scan`.

    Args:
      denoise: the noise predictor, closed over its parameters and conditioning.
      keys: [B] per-sample PRNG keys.
      event_shape: shape of one sample, e.g. (horizon, 2).
      timesteps: decreasing training timesteps to visit (see `ddpm_timesteps`, `ddim_timesteps`).
      eta: 0 = deterministic DDIM, 1 = DDPM posterior variance.
      clip: predicted x_0 is clipped to [-clip, clip] (data normalized to [-1, 1]); None = no clipping.
    Returns: [B, *event_shape] float32.
    """
    timesteps = np.asarray(timesteps, np.int32)
    if timesteps.ndim != 1 or len(timesteps) == 0 or np.any(np.diff(timesteps) >= 0):
        raise ValueError(f"timesteps must be a non-empty decreasing sequence, got {timesteps}")
    if timesteps[0] >= schedule.num_steps or timesteps[-1] < 0:
        raise ValueError(f"timesteps must lie in [0, {schedule.num_steps}), got {timesteps}")
    prev = np.append(timesteps[1:], -1).astype(np.int32)
    abar = schedule.alphas_cumprod
    batch = keys.shape[0]

    def normal(step_keys: jax.Array) -> jax.Array:
        return jax.vmap(lambda k: jax.random.normal(k, event_shape, jnp.float32))(step_keys)

    def expand(v: jax.Array) -> jax.Array:
        return v.reshape((1,) * (1 + len(event_shape)))

    def step(x: jax.Array, inputs: tuple[jax.Array, jax.Array, jax.Array]) -> tuple[jax.Array, None]:
        index, t, t_prev = inputs
        a_t = expand(abar[t])
        a_prev = expand(jnp.where(t_prev >= 0, abar[jnp.maximum(t_prev, 0)], 1.0))
        eps = denoise(x, jnp.full((batch,), t, jnp.int32))
        x0 = (x - jnp.sqrt(1 - a_t) * eps) / jnp.sqrt(a_t)
        if clip is not None:
            x0 = jnp.clip(x0, -clip, clip)
        eps = (x - jnp.sqrt(a_t) * x0) / jnp.sqrt(1 - a_t)  # consistent with the (clipped) x_0
        sigma = eta * jnp.sqrt((1 - a_prev) / (1 - a_t) * (1 - a_t / a_prev))
        noise = normal(jax.vmap(jax.random.fold_in, in_axes=(0, None))(keys, index + 1))
        x = jnp.sqrt(a_prev) * x0 + jnp.sqrt(jnp.maximum(1 - a_prev - sigma**2, 0.0)) * eps + sigma * noise
        return x, None

    x_init = normal(jax.vmap(jax.random.fold_in, in_axes=(0, None))(keys, 0))
    indices = jnp.arange(len(timesteps), dtype=jnp.int32)
    x, _ = jax.lax.scan(step, x_init, (indices, jnp.asarray(timesteps), jnp.asarray(prev)))
    return x
