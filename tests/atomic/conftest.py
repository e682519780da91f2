"""Fixtures of the atomic-policy tests: a tiny model config and its parameters."""

from __future__ import annotations

import jax
import pytest

from cast_jax.models.atomic import AtomicModelConfig, init_params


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
