"""End to end through the shared trainer: `--config=atomic` on a small RLDS dataset, resume, AtomicPolicy.load."""

from __future__ import annotations

import numpy as np
import pytest

from cast_jax.data import schema
from cast_jax.data.testing import random_walk

from .conftest import tiny_model_config


def write_dataset(root, num_train=6, num_val=2, frames=60, size=32):
    """Random-walk episodes with noise images: every command band is visited by the walk's turns."""
    rng = np.random.default_rng(0)
    splits = {}
    for split, n in (("train", num_train), ("val", num_val)):
        episodes = []
        for k in range(n):
            positions, yaws = random_walk(rng, frames, 0.2)
            images = [schema.encode_image(rng.integers(0, 256, (size, size, 3), np.uint8)) for _ in range(frames)]
            episodes.append(schema.hindsight_episode(f"{split}{k}", "sim_office", images, positions, yaws, (), 0.2))
        splits[split] = episodes
    schema.write_episodes(root, "walks", splits)
    return str(root)


@pytest.mark.slow
def test_train_resume_and_load(tmp_path):
    from cast_jax.atomic_policy import AtomicPolicy
    from cast_jax.train.loop import train
    from configs.atomic import get_config

    config = get_config("tiny")
    small = tiny_model_config().to_dict()
    config.model.update({k: tuple(v) if isinstance(v, list) else v for k, v in small.items() if k in config.model})
    config.data.source, config.data.name = "rlds", "walks"
    config.data.data_dir = write_dataset(tmp_path / "tfds")
    config.workdir = str(tmp_path / "run")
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
