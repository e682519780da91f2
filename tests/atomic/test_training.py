"""End to end through the shared trainer: `--config=atomic` on a small RLDS dataset, resume, AtomicPolicy.load."""

from __future__ import annotations

import numpy as np
import pytest

from .conftest import tiny_model_config


@pytest.mark.slow
def test_train_resume_and_load(tmp_path, behaviour_data):
    from cast_jax.policies import AtomicPolicy
    from cast_jax.train.loop import train
    from configs.atomic import get_config

    config = get_config("tiny")
    small = tiny_model_config().to_dict()
    config.model.update({k: tuple(v) if isinstance(v, list) else v for k, v in small.items() if k in config.model})
    config.data.source, config.data.name, config.data.data_dir = "rlds", "behaviours", behaviour_data
    config.data.shuffle_buffer, config.data.num_threads = 200, 1
    config.workdir, config.cache_dir = str(tmp_path / "run"), str(tmp_path / "cache")
    config.batch_size, config.eval.batch_size, config.eval.num_batches = 12, 12, 1
    config.num_steps, config.save_interval, config.eval_interval, config.log_interval = 2, 2, 2, 1
    config.optimizer.warmup_steps = 0
    config.checkpoint.async_save = False
    first = train(config)
    assert first["step"] == 2 and np.isfinite(first["metrics"]["loss"])
    config.num_steps = 3
    assert train(config)["step"] == 3  # resumed from step 2 (config, data position and EMA restored)

    policy = AtomicPolicy.load(config.workdir)
    images = np.zeros((2, policy.config.context, 32, 32, 3), np.uint8)
    chunks = policy.sample(images, ["turn left", "stop"], seed=0)
    assert chunks.shape == (2, 8, 2) and np.isfinite(chunks).all()
    np.testing.assert_array_equal(chunks, AtomicPolicy.load(config.workdir).sample(images, ["turn left", "stop"], 0))
