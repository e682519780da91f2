"""Fixtures of the serving tests: a tiny trained VLA run, its policy with varied outputs, a tiny atomic policy,
and servers on free loopback ports (cast_jax.serving.server.BackgroundServer)."""

from __future__ import annotations

from pathlib import Path

import jax
import numpy as np
import pytest

from tests.models.conftest import context_dependent
from tests.train.conftest import tiny_config

RUN_STEPS = 3
INSTRUCTIONS = ["turn left", "go forward", "stop", "move to the red chair", "turn right", "follow the wall"]


@pytest.fixture(scope="session")
def vla_run(tmp_path_factory) -> Path:
    """A nav:tiny run of a few steps (trained in this process); its workdir."""
    from cast_jax.train import loop

    root = tmp_path_factory.mktemp("vla")
    workdir = root / "run"
    config = tiny_config(workdir, root / "cache", num_steps=RUN_STEPS, save_interval=RUN_STEPS,
                         eval_interval=0, **{"optimizer.warmup_steps": 0, "metrics.tensorboard": False,
                                                            "checkpoint.async_save": False})
    assert loop.train(config)["step"] == RUN_STEPS
    return workdir


@pytest.fixture(scope="session")
def vla_policy(vla_run):
    """The run's policy with a stronger MLP branch, so that decoded chunks vary with the input (a briefly trained
    tiny model emits one bin everywhere, which would make equality checks weak)."""
    from cast_jax import policies

    policy = policies.load(vla_run)
    policy.params = context_dependent(policy.params)
    return policy


@pytest.fixture(scope="session")
def atomic_policy():
    """A random-init tiny atomic policy (2 context frames of 32 px)."""
    from cast_jax.data.config import Normalization
    from cast_jax.data.normalization import ActionNormalization
    from cast_jax.models.atomic import init_params
    from cast_jax.policies import AtomicPolicy
    from tests.atomic.conftest import tiny_model_config

    config = tiny_model_config()
    return AtomicPolicy(config, init_params(config, jax.random.key(0)),
                        ActionNormalization(Normalization.MINMAX, [0.8, 0.0], [0.5, 0.4]))


def images(n: int, size: int = 28, seed: int = 0) -> list[np.ndarray]:
    """n random uint8 [size, size, 3] frames, the last one of another size (the policy resizes it)."""
    rng = np.random.default_rng(seed)
    out = [rng.integers(0, 256, (size, size, 3), np.uint8) for _ in range(n)]
    if n > 1:
        out[-1] = rng.integers(0, 256, (40, 30, 3), np.uint8)
    return out


def context_frames(policy, n: int, seed: int = 0) -> list[np.ndarray]:
    """n random observations uint8 [context, h, w, 3] for the atomic policy."""
    rng = np.random.default_rng(seed)
    c = policy.config
    return [rng.integers(0, 256, (c.context, *c.input_size, 3), np.uint8) for _ in range(n)]
