"""The trainer's and exporter's user-given paths on a remote filesystem (ram://, standing in for gs://): the
tokenizer and an export read / written in place; a missing or denied workdir, tokenizer, init_from or data_dir
named before anything is built."""

from __future__ import annotations

import json

import pytest
import tensorflow as tf

from cast_jax import fs
from cast_jax.tasks.base import build_task
from cast_jax.train import loop
from tests.remote_fs import epath_knows_ram, new_bucket

from .conftest import tiny_config


def test_tokenizer_is_read_from_a_remote_path(session_dirs, tmp_path):
    trained = build_task(tiny_config(tmp_path / "a", session_dirs["cache"])).tokenizer_spec().model_bytes()
    url = f"{new_bucket()}/tokenizers/spm.model"
    fs.makedirs(url.rpartition("/")[0])
    fs.write_bytes(url, trained)
    task = build_task(tiny_config(tmp_path / "b", session_dirs["cache"],
                                  **{"tokenizer.path": url, "tokenizer.train_vocab_size": 0}))
    assert task.tokenizer_spec().model_bytes() == trained


@pytest.mark.parametrize("field", ["tokenizer.path", "init_from"])
def test_missing_remote_inputs_are_named_before_compute(field, session_dirs, tmp_path, monkeypatch):
    url = f"{new_bucket()}/missing/{'spm.model' if field == 'tokenizer.path' else 'ckpt.npz'}"
    extra = {field: url, **({"tokenizer.train_vocab_size": 0} if field == "tokenizer.path" else {})}
    config = tiny_config(tmp_path / "run", session_dirs["cache"], **extra)
    monkeypatch.setattr(loop, "build", lambda *a, **k: pytest.fail("built the run before checking its inputs"))
    with pytest.raises(Exception, match=rf"{url}: no such file") as info:
        loop.train(config)
    assert type(info.value).__name__ in ("RemotePathError", "CheckpointError")


def test_missing_remote_data_dir_is_named_before_compute(session_dirs, tmp_path, monkeypatch):
    url = f"{new_bucket()}/tfds"
    config = tiny_config(tmp_path / "run", session_dirs["cache"], **{"data.source": "rlds", "data.data_dir": url})
    monkeypatch.setattr(loop, "build", lambda *a, **k: pytest.fail("built the run before checking its inputs"))
    with pytest.raises(fs.RemotePathError, match=rf"config.data.data_dir={url}: no such directory"):
        loop.train(config)


def test_workdir_without_write_permission_is_named(session_dirs, tmp_path, monkeypatch):
    url = f"{new_bucket()}/runs/nav"

    def denied(path, data):
        raise tf.errors.PermissionDeniedError(None, None, f"403: caller does not have storage.objects.create on {path}")

    monkeypatch.setattr(fs, "write_bytes", denied)
    monkeypatch.setattr(loop.checkpoints, "make_manager", lambda *a: pytest.fail("opened the workdir's checkpoints"))
    with pytest.raises(fs.RemotePathError, match=rf"config.workdir={url}: cannot be written \(PermissionDenied"):
        loop.train(tiny_config(url, session_dirs["cache"]))


def test_remote_workdir_side_files(session_dirs, monkeypatch):
    """What the trainer writes beside Orbax's checkpoints goes through epath: metrics and data state."""
    from cast_jax.train import metrics

    epath_knows_ram(monkeypatch)
    url = f"{new_bucket()}/runs/nav"
    fs.check_writable(url, "config.workdir")
    writer = metrics.MetricWriter(url, tiny_config(url, session_dirs["cache"]), resumed_from=None)
    writer.write(1, {"loss": 0.5})
    writer.close()
    assert [r["loss"] for r in metrics.read_jsonl(url) if "loss" in r] == [0.5]


@pytest.mark.slow
def test_export_to_a_remote_out(reference_run, tmp_path):
    from cast_jax.export_hf import export

    url = f"{new_bucket()}/export/hf"
    assert export(str(reference_run), url) == url
    local = export(str(reference_run), str(tmp_path / "hf"))
    names = sorted(p.name for p in local.iterdir())
    assert fs.listdir(url) == names
    for name in names:
        assert fs.read_bytes(f"{url}/{name}") == (local / name).read_bytes(), name
    assert json.loads(fs.read_text(f"{url}/cast_jax_run.json"))["step"] == 30
