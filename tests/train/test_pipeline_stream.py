"""The input pipeline as a trainer stream: its saved position continues the exact stream in a new process,
on the demo's data (explored, augmented with the oracle and a 2-step atomic policy)."""

from __future__ import annotations

import numpy as np
import pytest

from cast_jax import demo
from cast_jax.tasks.base import build_task
from cast_jax.train.config_loading import config_from_args

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def demo_config(tmp_path_factory):
    root = tmp_path_factory.mktemp("demo")
    settings = [("workdir", str(root / "run")), ("cache_dir", str(root / "cache")), ("demo.num_trajectories", "4"),
                ("demo.image_size", "32"), ("demo.atomic_steps", "2")]
    data_dir, corpus = demo.prepare_data(config_from_args("nav:demo", settings), started=0.0)
    return config_from_args("nav:demo", [
        *settings, ("data.data_dir", str(data_dir)), ("tokenizer.train_corpus", str(corpus)), ("batch_size", "4"),
        ("data.shuffle_buffer", "64"), ("data.num_threads", "1")])


def _take(stream, n):
    it = iter(stream)
    return [next(it) for _ in range(n)]


def test_batches_have_the_model_layout(demo_config):
    task = build_task(demo_config)
    batch = _take(task.train_stream(0, 1), 1)[0]
    assert batch.image.shape == (4, 56, 56, 3) and batch.image.dtype == np.uint8
    assert batch.tokens.shape == batch.loss_mask.shape == (4, demo_config.max_prefix_len + 17)
    assert batch.actions.shape == (4, 8, 2) and set(np.unique(batch.branch_id)) <= {0, 1}
    assert list(task.metadata()["action_normalization"]) == ["sim_cast/hindsight", "sim_cast/counterfactual"]


def test_saved_position_continues_the_stream(demo_config):
    task = build_task(demo_config)
    stream = task.train_stream(0, 1)
    it = iter(stream)
    for _ in range(3):
        next(it)
    state = stream.get_state()
    expected = [next(it) for _ in range(2)]
    # A new task built from the checkpoint's metadata (statistics included) resumes at batch 4.
    resumed = build_task(demo_config, task.metadata()).train_stream(0, 1)
    resumed.set_state(state)
    for want, got in zip(expected, _take(resumed, 2), strict=True):
        want, got = vars(want), vars(got)
        assert want.keys() == got.keys()
        for k in want:
            np.testing.assert_array_equal(want[k], got[k], err_msg=k)
