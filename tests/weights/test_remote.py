"""Checkpoints on a remote filesystem (tf.io.gfile's in-memory ram://, standing in for gs://): opened in place,
the .npz streamed (headers first, one array at a time), and bad remote paths named before anything loads."""

from __future__ import annotations

import uuid

import numpy as np
import pytest
import tensorflow as tf

from cast_jax import fs
from cast_jax.weights import CheckpointError, open_checkpoint, save_hf
from tests.weights.helpers import random_params, tiny_config


def _upload(local, remote: str) -> str:
    if local.is_dir():
        fs.copy_tree(local, remote)
    else:
        fs.makedirs(remote.rpartition("/")[0])
        fs.write_bytes(remote, local.read_bytes())
    return remote


@pytest.fixture
def bucket() -> str:
    return f"ram://bucket-{uuid.uuid4().hex[:8]}"


def _assert_same_params(a: dict, b: dict) -> None:
    import jax

    jax.tree.map(lambda x, y: np.testing.assert_array_equal(np.asarray(x), np.asarray(y)), a, b)


def test_npz_is_read_in_place_and_streamed(npz_checkpoint, bucket, monkeypatch):
    path, config, params = npz_checkpoint
    url = _upload(path, f"{bucket}/ckpt/tiny.npz")
    read = {"bytes": 0}
    real_open = fs.open_file

    class Counting:
        """Counts what is read through each file object the reader opens."""

        def __init__(self, f):
            self._f = f

        def read(self, n=-1):
            data = self._f.read(n)
            read["bytes"] += len(data)
            return data

        def __getattr__(self, name):
            return getattr(self._f, name)

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            self._f.close()

    monkeypatch.setattr(fs, "open_file", lambda p, mode="rb": Counting(real_open(p, mode)))
    checkpoint = open_checkpoint(url, config)
    # Opening reads the zip directory and each array's header (a few KiB per member), no array's data:
    # less than the file without its largest array.
    largest = max(checkpoint.tensors.values(), key=lambda t: t.nbytes)
    assert 0 < read["bytes"] < path.stat().st_size - largest.nbytes, (read, path.stat().st_size)
    before = read["bytes"]
    largest.load()  # one array: about its own size more
    assert largest.nbytes <= read["bytes"] - before < largest.nbytes + 2**16
    assert checkpoint.path == url and checkpoint.format == "big_vision"
    _assert_same_params(checkpoint.params(), params)
    local = open_checkpoint(path, config)
    assert sorted(local.tensors) == sorted(checkpoint.tensors)


def test_hf_directory_is_read_in_place(bucket, tmp_path):
    config = tiny_config("gqa")
    params = random_params(config, seed=3)
    local = save_hf(params, config, tmp_path / "hf")
    checkpoint = open_checkpoint(_upload(local, f"{bucket}/hf"), config)
    assert checkpoint.format == "hf"
    _assert_same_params(checkpoint.params(), open_checkpoint(local, config).params())


def test_missing_remote_checkpoint_is_named(bucket):
    with pytest.raises(CheckpointError, match=rf"{bucket}/nope\.npz: no such file or directory"):
        open_checkpoint(f"{bucket}/nope.npz")


def test_unreadable_remote_checkpoint_is_named(npz_checkpoint, bucket, monkeypatch):
    path, config, _ = npz_checkpoint
    url = _upload(path, f"{bucket}/denied.npz")

    def denied(p, mode="rb"):  # what GCS answers for a bucket without permission
        raise tf.errors.PermissionDeniedError(None, None, f"Error executing an HTTP request: 403 on {p}")

    monkeypatch.setattr(fs, "open_file", denied)
    with pytest.raises(CheckpointError, match=rf"{url}: cannot be read \(PermissionDeniedError"):
        open_checkpoint(url, config)
    with pytest.raises(fs.RemotePathError, match=rf"config.init_from={url}: cannot be read"):
        fs.check_file(url, "config.init_from")
