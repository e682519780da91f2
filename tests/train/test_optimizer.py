"""Schedule, clipping, weight decay, freezing and gradient accumulation on a toy model."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import pytest

from cast_jax.errors import ConfigError
from cast_jax.train import mesh as mesh_lib
from cast_jax.train import optimizer
from cast_jax.train import state as state_lib
from cast_jax.train.config_loading import load_config
from cast_jax.train.step import make_train_step


def _opt(**kw) -> ml_collections.ConfigDict:
    c = load_config("nav:tiny").optimizer
    c.update(kw)
    return c


def test_schedule_warms_up_and_ends_where_it_says():
    s = optimizer.learning_rate_schedule(_opt(lr=1e-3, warmup_steps=10, end_lr_fraction=0.1), num_steps=100)
    assert float(s(0)) == 0.0
    assert float(s(10)) == pytest.approx(1e-3)
    assert float(s(55)) == pytest.approx(1e-3 * (0.1 + 0.9 * 0.5), rel=1e-5)  # half-way down the cosine
    assert float(s(100)) == pytest.approx(1e-4)


def test_warmup_longer_than_the_run_is_an_error():
    with pytest.raises(ConfigError, match="warmup_steps=100"):
        optimizer.learning_rate_schedule(_opt(warmup_steps=100), num_steps=100)


def test_freeze_regex():
    params = {"img": {"head": {"kernel": jnp.ones((2, 2))}}, "llm": {"w": jnp.ones((2, 2))}}
    assert optimizer.frozen_mask(params, "^img/") == {"img": {"head": {"kernel": True}}, "llm": {"w": False}}
    with pytest.raises(ConfigError, match="matches no parameter"):
        optimizer.frozen_mask(params, "^vision/")
    with pytest.raises(ConfigError, match="not a valid regex"):
        optimizer.frozen_mask(params, "([")


def _toy(accum_steps: int = 1, freeze: str = "", weight_decay: float = 0.0, steps: int = 3, ema_decay: float = 0.0,
         history: list | None = None):
    """A linear regression trained with the real step; returns the final state and metrics."""
    params = {"frozen": {"w": jnp.full((3, 2), 0.5)}, "net": {"w": jnp.zeros((3, 2)), "b": jnp.ones((2,))}}

    def loss_fn(p, batch, rng):
        del rng
        pred = batch["x"] @ (p["net"]["w"] + p["frozen"]["w"]) + p["net"]["b"]
        return jnp.mean((pred - batch["y"]) ** 2), {}

    opt = _opt(lr=0.1, warmup_steps=0, weight_decay=weight_decay, grad_clip=0.0, freeze=freeze)
    tx = optimizer.make_optimizer(opt, 10, params)
    mesh = mesh_lib.make_mesh(ml_collections.ConfigDict({"data": 1, "fsdp": -1}), jax.devices()[:1])
    step = jax.jit(make_train_step(loss_fn, tx, optimizer.learning_rate_schedule(opt, 10),
                                   optimizer.frozen_mask(params, freeze), jax.random.PRNGKey(0), mesh, accum_steps,
                                   ema_decay))
    state = state_lib.create(lambda _: params, tx, jax.random.PRNGKey(0), use_ema=ema_decay > 0)
    rng = np.random.default_rng(0)
    for _ in range(steps):
        x = rng.normal(size=(8, 3)).astype(np.float32)
        state, metrics = step(state, {"x": x, "y": x[:, :2] * 2.0})
        if history is not None:
            history.append(state.params)
    return state, metrics


def test_gradient_accumulation_matches_the_full_batch():
    (full, m1), (accumulated, m4) = _toy(accum_steps=1), _toy(accum_steps=4)
    full, accumulated = full.params, accumulated.params
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6), full, accumulated)
    assert float(m4["grad_norm"]) == pytest.approx(float(m1["grad_norm"]), rel=1e-5)


def test_frozen_parameters_do_not_move():
    state, metrics = _toy(freeze="^frozen/")
    params = state.params
    np.testing.assert_array_equal(params["frozen"]["w"], np.full((3, 2), 0.5))
    assert not np.allclose(params["net"]["w"], 0.0)
    assert float(metrics["lr"]) > 0


def test_weight_decay_skips_vectors():
    params = {"w": jnp.ones((3, 2)), "b": jnp.ones((2,))}
    tx = optimizer.make_optimizer(_opt(lr=0.1, warmup_steps=0, weight_decay=0.5, grad_clip=0.0), 10, params)
    zero = jax.tree.map(jnp.zeros_like, params)
    updates, _ = tx.update(zero, tx.init(params), params)
    np.testing.assert_allclose(updates["w"], -0.1 * 0.5 * np.ones((3, 2)), rtol=1e-6)  # lr at step 0 of 10
    np.testing.assert_array_equal(updates["b"], np.zeros(2))


def test_ema_tracks_the_parameters():
    history = []
    state, _ = _toy(ema_decay=0.5, history=history)
    initial = {"frozen": {"w": np.full((3, 2), 0.5)}, "net": {"w": np.zeros((3, 2)), "b": np.ones((2,))}}
    expected = initial
    for params in history:
        expected = jax.tree.map(lambda e, p: 0.5 * e + 0.5 * np.asarray(p), expected, params)
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-6), state.ema, expected)
