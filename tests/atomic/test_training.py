"""End to end through the shared trainer: `--config=atomic` on a small RLDS dataset, resume, AtomicPolicy.load."""

from __future__ import annotations

import numpy as np
import pytest

from .conftest import tiny_training_config


@pytest.mark.slow
def test_train_resume_and_load(tmp_path, behaviour_data):
    from cast_jax.policies import AtomicPolicy
    from cast_jax.train.loop import train

    config = tiny_training_config(behaviour_data, tmp_path, steps=2, eval_interval=2)
    first = train(config)
    assert first["step"] == 2 and np.isfinite(first["metrics"]["loss"])
    config.num_steps = 3
    assert train(config)["step"] == 3  # resumed from step 2 (config, data position and EMA restored)

    policy = AtomicPolicy.load(config.workdir)
    images = np.zeros((2, policy.config.context, 32, 32, 3), np.uint8)
    chunks = policy.sample(images, ["turn left", "stop"], seed=0)
    assert chunks.shape == (2, 8, 2) and np.isfinite(chunks).all()
    np.testing.assert_array_equal(chunks, AtomicPolicy.load(config.workdir).sample(images, ["turn left", "stop"], 0))
