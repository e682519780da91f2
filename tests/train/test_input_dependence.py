"""The input-dependence probe of VLATask.evaluate (`uses/image`, `uses/instruction`): the rise of the
teacher-forced loss when an example gets another example's image or instruction."""

from __future__ import annotations

import jax
import numpy as np
import pytest

from cast_jax.data.batches import PromptEncoder, make_model_inputs
from cast_jax.tasks.vla import VLATask
from cast_jax.train.config_loading import config_from_args

INSTRUCTIONS = ["go", "move along the white wall on the right", "turn left", "move to the red couch"]


@pytest.fixture(scope="module")
def task(tmp_path_factory) -> VLATask:
    cache = tmp_path_factory.mktemp("cache")
    return VLATask(config_from_args("nav:tiny", [("cache_dir", str(cache)), ("workdir", str(cache / "run"))]))


@pytest.fixture(scope="module")
def params(task):
    return task.init_params(jax.random.PRNGKey(0))


@pytest.fixture(scope="module")
def evaluate(task):
    return jax.jit(task.evaluate)


def _batch(task, images, instructions):
    tok = task.action_tokenizer
    actions = np.random.default_rng(1).uniform(-1, 1, (len(instructions), tok.horizon, tok.action_dim))
    zeros = np.zeros(len(instructions), np.int32)
    return make_model_inputs(images, instructions, actions.astype(np.float32), dataset_id=zeros, branch_id=zeros,
                             encoder=PromptEncoder(task.tokenizer_spec()))


def _mean(pair) -> float:
    total, count = (float(x) for x in pair)
    return total / count


def test_the_instruction_probe_is_the_loss_of_the_batch_with_swapped_instructions(task, params, evaluate):
    images = np.random.default_rng(0).integers(0, 256, (4, 28, 28, 3), dtype=np.uint8)
    batch = _batch(task, images, INSTRUCTIONS)
    out = evaluate(params, batch, jax.random.PRNGKey(0))
    order = np.roll(np.arange(4), 1)  # example i gets example i - 1's instruction, as the probe does
    swapped = _batch(task, images, [INSTRUCTIONS[j] for j in order])
    rise = np.asarray(task._token_nll(params, swapped)) - np.asarray(task._token_nll(params, batch))
    assert float(out["uses/instruction"][1]) == 4
    np.testing.assert_allclose(_mean(out["uses/instruction"]), rise.mean(), rtol=1e-4, atol=1e-6)
    assert float(out["uses/image"][1]) == 4 and np.isfinite(_mean(out["uses/image"]))


def test_identical_inputs_are_not_counted(task, params, evaluate):
    image = np.random.default_rng(0).integers(0, 256, (1, 28, 28, 3), dtype=np.uint8).repeat(4, 0)
    out = evaluate(params, _batch(task, image, ["turn left"] * 4), jax.random.PRNGKey(0))
    assert float(out["uses/image"][1]) == 0 and float(out["uses/image"][0]) == 0
    assert float(out["uses/instruction"][1]) == 0 and float(out["uses/instruction"][0]) == 0
