"""Bridge-layout RLDS selected from the config, through the trainer's input pipeline, as 512-bin action tokens."""

from __future__ import annotations

import ml_collections
import numpy as np
import pytest
import tensorflow_datasets as tfds

from cast_jax.errors import ConfigError
from cast_jax.tasks import pipeline_stream
from cast_jax.tasks.vla import VLATask
from cast_jax.train.config_loading import load_config
from configs import common


def bridge_config(tabletop_data, tmp_path, spm_model_path: str) -> ml_collections.ConfigDict:
    """`manip:bridge` with a tiny model, pointed at the tabletop demonstrations."""
    c = load_config("manip:bridge")
    common.tiny_model(c)
    c.tokenizer.train_vocab_size = 0
    c.tokenizer.path = spm_model_path
    c.data.data_dir = str(tabletop_data / "tfds")
    c.data.datasets = "tabletop"
    c.data.augment = False
    c.data.shuffle_buffer = 32
    c.data.num_threads = 1
    c.batch_size = 8
    c.cache_dir = str(tmp_path / "cache")
    c.workdir = str(tmp_path / "run")
    return c


def raw_actions(tabletop_data) -> np.ndarray:
    """[N, 7] every train step's action."""
    builder = tfds.builder_from_directory(str(tabletop_data / "tfds" / "tabletop" / "1.0.0"))
    return np.concatenate([np.stack([s["action"] for s in ep["steps"]])
                           for ep in tfds.as_numpy(builder.as_dataset(split="train"))])


def test_manip_bridge_batches_7d_actions_as_512_bin_tokens(tabletop_data, tmp_path, spm_model_path):
    c = bridge_config(tabletop_data, tmp_path, spm_model_path)
    task = VLATask(c)
    stream = task.train_stream(0, 1)
    assert stream.pipeline.dataset_names == ["tabletop/hindsight"]
    batch = next(iter(stream))
    tokenizer = task.action_tokenizer
    assert (tokenizer.num_bins, tokenizer.horizon, tokenizer.action_dim) == (512, 1, 7)
    assert batch.actions.shape == (8, 1, 7) and batch.action_mask.all()
    # The suffix is the chunk's 7 bin tokens, then EOS; the loss covers them.
    first = np.argmax(batch.mask_ar, axis=1)
    for i in range(8):
        ids = batch.tokens[i, first[i] : first[i] + 7]
        np.testing.assert_array_equal(ids, tokenizer.encode(batch.actions[i]))
        assert batch.loss_mask[i, first[i] : first[i] + 7].all()
    # Each target is a recorded step's action under the source's normalization (the gripper left raw).
    norm = stream.pipeline.normalization(0)
    assert norm.center[6] == 0 and norm.scale[6] == 1
    raw = raw_actions(tabletop_data)
    restored = np.clip(batch.actions[:, 0], -1, 1) * norm.scale + norm.center
    clipped = np.clip((raw - norm.center) / norm.scale, -1, 1) * norm.scale + norm.center
    for row in restored:
        assert np.abs(clipped - row).max(-1).min() < 1e-5
    assert set(np.unique(batch.actions[:, 0, 6])) <= {0.0, 1.0}


def test_standardize_names_the_key_and_the_choices(tabletop_data, tmp_path, spm_model_path):
    c = bridge_config(tabletop_data, tmp_path, spm_model_path)
    c.data.standardize = "bridgee"
    with pytest.raises(ConfigError, match=r"config\.data\.standardize='bridgee'.*'bridge', 'cast', 'cast_manip'"):
        pipeline_stream.vla_pipeline_config(c, split="train", batch_size=8, image_size=28, horizon=1)


def test_a_layout_without_branches_rejects_counterfactual_weights(tabletop_data, tmp_path, spm_model_path):
    c = bridge_config(tabletop_data, tmp_path, spm_model_path)
    c.data.branch_weights.counterfactual = 1.0
    with pytest.raises(ConfigError, match=r"standardize='bridge' reads episodes without CAST branches.*counterfactual"):
        pipeline_stream.vla_pipeline_config(c, split="train", batch_size=8, image_size=28, horizon=1)


def test_manip_reads_the_cast_schema_with_actions():
    c = load_config("manip")
    assert (c.data.standardize, c.actions.num_bins, c.actions.dim) == ("cast_manip", 512, 7)
    assert load_config("nav").data.standardize == "cast"
