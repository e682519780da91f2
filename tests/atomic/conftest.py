"""Fixtures of the atomic-policy tests: a tiny model config, its parameters, a small RLDS dataset, and the one-step
training run of that model every test area shares (tests/conftest.py: `atomic_run`)."""

from __future__ import annotations

from pathlib import Path

import jax
import numpy as np
import pytest

from cast_jax.models.atomic import AtomicModelConfig, init_params

# (turn rate rad/step, speed m/step, steps) of the behaviours the test episodes are made of.
BEHAVIOURS = {"forward": (0.0, 0.2, 12), "left": (0.3, 0.2, 6), "right": (-0.3, 0.2, 6),
              "gentle left": (0.04, 0.2, 12), "gentle right": (-0.04, 0.2, 12), "still": (0.0, 0.0, 12)}
SPACING = 0.2


def tiny_model_config(**overrides) -> AtomicModelConfig:
    """A few-thousand-parameter policy on 32 px frames (seconds to compile on a CPU)."""
    fields = dict(
        encoder_width=0.25, encoder_depth=0.2, encoder_head_channels=64, input_size=(32, 32), image_size=(32, 32),
        context=2, embed_dim=32, fusion_layers=1, fusion_heads=2, unet_dims=(16, 32), norm_groups=4,
        mlp_width=32, mlp_blocks=1, time_embed_dim=16, max_command_bytes=16, text_layers=1,
    )
    return AtomicModelConfig(**{**fields, **overrides})


@pytest.fixture(scope="session")
def tiny_config() -> AtomicModelConfig:
    return tiny_model_config()


@pytest.fixture(scope="session")
def tiny_params(tiny_config):
    return init_params(tiny_config, jax.random.key(0))


def behaviour_episode(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Every behaviour once, in a random order, then 10 straight steps: positions [N, 2], yaws [N]."""
    order = rng.permutation(list(BEHAVIOURS))
    parts = [BEHAVIOURS[b] for b in order] + [(0.0, SPACING, 10)]
    rates = np.concatenate([np.full(n, r) for r, _, n in parts])
    speeds = np.concatenate([np.full(n, v) for _, v, n in parts])
    yaws = rng.uniform(-3, 3) + np.concatenate([[0.0], np.cumsum(rates)])
    steps = np.stack([np.cos(yaws[:-1]), np.sin(yaws[:-1])], -1) * speeds[:, None]
    return np.concatenate([np.zeros((1, 2)), np.cumsum(steps, 0)]), np.angle(np.exp(1j * yaws))


def frame_image(episode: int, frame: int, size: int = 32) -> np.ndarray:
    """A flat image tagging (episode, frame): red = 3 * frame, green = 20 * episode (JPEG keeps flat colours)."""
    image = np.zeros((size, size, 3), np.uint8)
    image[..., 0], image[..., 1] = (3 * frame) % 256, (20 * episode) % 256
    return image


NUM_TRAIN, NUM_VAL = 8, 4


def behaviour_episodes(seed: int = 0) -> dict[str, list[tuple[str, np.ndarray, np.ndarray]]]:
    """{split: [(episode id, positions, yaws)]} of the "behaviours" dataset."""
    rng = np.random.default_rng(seed)
    out, k = {}, 0
    for split, n in (("train", NUM_TRAIN), ("val", NUM_VAL)):
        out[split] = []
        for _ in range(n):
            out[split].append((f"ep{k}", *behaviour_episode(rng)))
            k += 1
    return out


def write_behaviour_dataset(root, seed: int = 0) -> str:
    """A CAST-schema dataset "behaviours" (train/val) whose episodes hold samples of all six commands."""
    from cast_jax.data import schema

    splits = {}
    for split, episodes in behaviour_episodes(seed).items():
        splits[split] = [
            schema.hindsight_episode(
                name, "sim_office", [schema.encode_image(frame_image(int(name[2:]), i)) for i in range(len(yaws))],
                positions, yaws, (), SPACING)
            for name, positions, yaws in episodes]
    schema.write_episodes(root, "behaviours", splits)
    return str(root)


def tiny_training_config(data_dir: str, root: Path, steps: int, eval_interval: int = 0):
    """configs/atomic.py's tiny variant with tiny_model_config's model, on the "behaviours" dataset in `data_dir`,
    training `steps` steps into root/run (saved at the last step, evaluated every `eval_interval` steps)."""
    from configs.atomic import get_config

    config = get_config("tiny")
    small = tiny_model_config().to_dict()
    config.model.update({k: tuple(v) if isinstance(v, list) else v for k, v in small.items() if k in config.model})
    config.data.source, config.data.name, config.data.data_dir = "rlds", "behaviours", data_dir
    config.data.shuffle_buffer, config.data.num_threads = 200, 1
    config.workdir, config.cache_dir = str(root / "run"), str(root / "cache")
    config.batch_size, config.eval.batch_size, config.eval.num_batches = 12, 12, 1
    config.num_steps, config.save_interval, config.eval_interval, config.log_interval = steps, steps, eval_interval, 1
    config.optimizer.warmup_steps = 0
    config.checkpoint.async_save = False
    return config


def train_tiny_run(root: Path) -> str:
    """Trains the tiny atomic policy of tests/atomic for one step (no evaluation) and returns its workdir."""
    from cast_jax.train.loop import train

    config = tiny_training_config(write_behaviour_dataset(root / "tfds"), root, steps=1)
    train(config)
    return config.workdir


@pytest.fixture(scope="session")
def behaviour_data(tmp_path_factory) -> str:
    """data_dir of the "behaviours" dataset (built once per test session)."""
    return write_behaviour_dataset(tmp_path_factory.mktemp("atomic_tfds"))
