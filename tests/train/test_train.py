"""A tiny run end to end in this process: the loss falls, metrics and checkpoints hold what they promise,
and bad input fails before any compute."""

from __future__ import annotations

import json

import jax
import numpy as np
import pytest

from cast_jax.errors import ConfigError
from cast_jax.policies.checkpoint import restore_meta
from cast_jax.train import checkpoints, loop, metrics
from cast_jax.train.config_loading import config_from_args

from .conftest import REFERENCE_STEPS, losses, tiny_config


def test_tiny_loss_falls(reference_run):
    curve = losses(reference_run)
    assert sorted(curve) == list(range(1, REFERENCE_STEPS + 1))
    first, last = np.mean([curve[s] for s in range(1, 6)]), np.mean([curve[s] for s in range(26, 31)])
    assert last < 0.75 * first, curve


def test_metrics_file(reference_run):
    rows = metrics.read_jsonl(str(reference_run))
    train_rows = [r for r in rows if "loss" in r]
    for key in ("token_accuracy", "action_l1", "action_l1_m", "grad_norm", "lr", "steps_per_s", "examples_per_s",
                "tokens_per_s"):
        assert key in train_rows[-1], key
    val = [r for r in rows if "val/loss" in r]
    assert [r["step"] for r in val] == [15, 30]
    for key in ("val/decoded_action_l1", "val/decoded_action_l1_m", "val/steer/all", "val/token_accuracy",
                "val/uses/image", "val/uses/instruction"):
        assert np.isfinite(val[-1][key]), key
    assert any(k.startswith("val/steer/branch/") for k in val[-1])
    assert any(k.startswith("val/steer/dataset/") for k in val[-1])
    import tensorflow as tf
    from tensorflow.core.util import event_pb2

    (events,) = (reference_run / "tensorboard").glob("events.out.tfevents.*")
    records = [event_pb2.Event.FromString(r.numpy()) for r in tf.data.TFRecordDataset(str(events))]
    tags = [v.tag for e in records for v in e.summary.value]
    assert tags.count("loss") == REFERENCE_STEPS and tags.count("val/steer/all") == 2


def test_checkpoint_carries_config_statistics_tokenizer_and_stream(reference_run, session_dirs):
    manager = checkpoints.make_manager(str(reference_run), tiny_config(reference_run, session_dirs["cache"]).checkpoint)
    assert manager.all_steps() == [10, 20, 25, 30]  # the last 3, plus every 10th
    meta = restore_meta(manager, 30)
    manager.close()
    assert meta["step"] == 30 and meta["config"]["num_steps"] == REFERENCE_STEPS
    assert meta["data_state"] == [{"index": 30}]
    task = meta["task"]
    assert task["tokenizer"]["action"]["num_bins"] == 32 and next(iter(task["action_normalization"]))
    assert task["policy"] == "vla" and task["metres_per_unit"] == 1.0
    assert task["tokenizer"]["model_b64"] and task["model"]["text"]["width"] == 32
    json.dumps(meta)


def test_fresh_nav_run_says_what_to_set(tmp_path):
    config = config_from_args("nav", [("workdir", str(tmp_path / "w"))])
    with pytest.raises(ConfigError) as e:
        loop.train(config)
    message = str(e.value)
    assert "--config.init_from" in message and "--config.data.data_dir" in message
    assert "python -m cast_jax.demo" in message


def test_mesh_that_does_not_divide(tmp_path, session_dirs):
    with pytest.raises(ConfigError, match=r"mesh.data=3 x mesh.fsdp=-1 does not fit the 1 devices"):
        loop.train(tiny_config(tmp_path / "w", session_dirs["cache"], **{"mesh.data": 3}))


def test_batch_that_does_not_divide_across_hosts():
    config = config_from_args("nav:tiny", [("batch_size", "16")])
    with pytest.raises(ConfigError, match=r"config.batch_size=16 does not divide across the 3 hosts"):
        loop.check_batch_sizes(config, num_devices=3, process_count=3)
    with pytest.raises(ConfigError, match=r"config.batch_size=16 does not divide over 32 devices"):
        loop.check_batch_sizes(config, num_devices=32, process_count=1)


def test_workdir_with_an_incompatible_run(reference_run, session_dirs):
    before = (reference_run / "metrics.jsonl").read_text()
    config = tiny_config(reference_run, session_dirs["cache"], **{"actions.num_bins": 64, "optimizer.lr": 0.1})
    with pytest.raises(ConfigError, match=r"different config(.|\n)*actions.num_bins: stored 32, now 64"
                                          r"(.|\n)*optimizer.lr: stored 0.003, now 0.1"):
        loop.train(config)
    assert (reference_run / "metrics.jsonl").read_text() == before  # nothing written, nothing lost


def test_fresh_run_with_ema_trains_and_checkpoints_the_ema(tmp_path, session_dirs):
    """EMA starts as a copy of the (possibly pretrained) params; the donated step must not see aliased buffers."""
    workdir = tmp_path / "ema"
    summary = loop.train(tiny_config(workdir, session_dirs["cache"], num_steps=3, eval_interval=100, save_interval=100,
                                     **{"optimizer.ema_decay": 0.9, "optimizer.warmup_steps": 0}))
    assert summary["step"] == 3
    assert np.isfinite(list(losses(workdir).values())).all()


def test_relative_workdir_checkpoints(tmp_path, session_dirs, monkeypatch):
    """`--config.workdir=runs/x` (relative, as the demo's default) must save and resume like an absolute one."""
    monkeypatch.chdir(tmp_path)
    config = tiny_config("runs/rel", session_dirs["cache"], num_steps=2, save_interval=1, eval_interval=100,
                         **{"optimizer.warmup_steps": 0})
    assert loop.train(config)["step"] == 2
    manager = checkpoints.make_manager("runs/rel", config.checkpoint)
    assert manager.all_steps() == [1, 2]
    manager.close()


def test_host_runs_at_most_steps_in_flight_ahead(tmp_path, session_dirs, monkeypatch):
    """Each dispatched step waits for the step STEPS_IN_FLIGHT before it (not for a whole log interval)."""
    waited: list[float] = []
    real = jax.block_until_ready

    def record(tree):
        out = real(tree)
        if isinstance(tree, dict) and "loss" in tree:
            waited.append(float(tree["loss"]))
        return out

    monkeypatch.setattr(loop.jax, "block_until_ready", record)
    workdir = tmp_path / "bounded"
    loop.train(tiny_config(workdir, session_dirs["cache"], num_steps=8, log_interval=8, eval_interval=100,
                           save_interval=100, **{"optimizer.warmup_steps": 0}))
    assert len(waited) == 8 - loop.STEPS_IN_FLIGHT  # steps 1 .. 8 - STEPS_IN_FLIGHT, one wait each
    assert np.isfinite(waited).all()
    assert list(losses(workdir)) == [8]
