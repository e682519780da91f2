"""End to end through the shared trainer: `--config=atomic` on a small RLDS dataset, resume, AtomicPolicy.load."""

from __future__ import annotations

import numpy as np
import pytest

from .conftest import tiny_training_config


@pytest.mark.slow
def test_train_resume_and_load(tmp_path, behaviour_data, atomic_run):
    from cast_jax.policies import AtomicPolicy
    from cast_jax.train.loop import train

    # One step first: the program of the session's `atomic_run` (the same model, batch and schedule on the same
    # data), which the XLA cache then holds; only the resumed run's step (num_steps is in its schedule) compiles.
    config = tiny_training_config(behaviour_data, tmp_path, steps=1, eval_interval=1)
    first = train(config)
    assert first["step"] == 1 and np.isfinite(first["metrics"]["loss"])
    config.num_steps = 2
    assert train(config)["step"] == 2  # resumed from step 1 (config, data position and EMA restored)

    policy = AtomicPolicy.load(config.workdir)
    images = np.zeros((2, policy.config.context, 32, 32, 3), np.uint8)
    chunks = policy.sample(images, ["turn left", "stop"], seed=0)
    assert chunks.shape == (2, 8, 2) and np.isfinite(chunks).all()
    np.testing.assert_array_equal(chunks, AtomicPolicy.load(config.workdir).sample(images, ["turn left", "stop"], 0))
