"""Serving preprocesses as training does: the prompt tokens a VLAPolicy builds are the training batch's."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cast_jax.data.batches import PromptEncoder, make_model_inputs
from cast_jax.policies import VLAPolicy
from cast_jax.tasks.vla import VLATask
from cast_jax.train.config_loading import config_from_args


@pytest.fixture(scope="module")
def task(tmp_path_factory) -> VLATask:
    cache = tmp_path_factory.mktemp("cache")
    return VLATask(config_from_args("nav:tiny", [("cache_dir", str(cache)), ("workdir", str(cache / "run"))]))


@pytest.fixture(scope="module")
def policy(task) -> VLAPolicy:
    return VLAPolicy.from_metadata(task.metadata(), params=None)  # text and images only: no parameters needed


@settings(max_examples=80, deadline=None)
@given(instruction=st.text(st.characters(codec="utf-8", exclude_categories=("Cs",)), max_size=60))
def test_serving_prompt_tokens_equal_the_training_batch_prefix(task, policy, instruction):
    image = np.zeros((1, 28, 28, 3), np.uint8)
    served = policy.inputs(image, [instruction])
    h, d = task.action_tokenizer.horizon, task.action_tokenizer.action_dim
    trained = make_model_inputs(image, [instruction], np.zeros((1, h, d), np.float32),
                                encoder=PromptEncoder(task.tokenizer_spec()))
    prefix = trained.input_mask & ~trained.mask_ar
    length = task.max_prefix_len
    np.testing.assert_array_equal(served.tokens[0], np.where(prefix, trained.tokens, 0)[0, :length])
    np.testing.assert_array_equal(served.input_mask[0], prefix[0, :length])
    assert not served.mask_ar.any()


def test_the_checkpointed_spec_embeds_the_tokenizer(task, policy):
    meta = task.metadata()["tokenizer"]
    assert policy.tokenizer.model_bytes() == task.text_tokenizer.serialized_model()
    assert meta["max_prefix_len"] == task.max_prefix_len and meta["prompt_template"] == "{instruction}"
    assert policy.action_tokenizer == task.action_tokenizer


def test_the_policy_decodes_as_the_run_was_configured(tmp_path):
    config = config_from_args("nav:tiny", [("cache_dir", str(tmp_path)), ("workdir", str(tmp_path / "run")),
                                           ("actions.order", "reverse_step_major"), ("actions.decoding", "median")])
    task = VLATask(config)
    policy = VLAPolicy.from_metadata(task.metadata(), params=None)
    assert policy.decoding == "median" and policy.action_tokenizer.order == "reverse_step_major"
    old = {k: v for k, v in task.metadata().items() if k != "decoding"}  # a run from before the field
    assert VLAPolicy.from_metadata(old, params=None).decoding == "argmax"
