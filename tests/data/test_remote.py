"""An RLDS data_dir on a remote filesystem (tf.io.gfile's ram://, standing in for gs://): the pipeline reads it
in place and yields what it yields from the same dataset on local disk; a missing one is named."""

from __future__ import annotations

import numpy as np
import pytest
from data_helpers import cast_source, pipeline_config

from cast_jax import fs
from cast_jax.data.config import TrajectoryConfig
from cast_jax.data.pipeline import DataPipeline
from cast_jax.data.rlds import DatasetNotFoundError
from tests.remote_fs import epath_knows_ram, new_bucket


def _batches(pipeline: DataPipeline) -> dict:
    batches = list(pipeline)
    return {k: np.concatenate([b[k] for b in batches]) for k in batches[0]}


def test_remote_data_dir_reads_like_local(branch_data, tmp_path, monkeypatch):
    epath_knows_ram(monkeypatch)
    url = f"{new_bucket()}/tfds"
    assert fs.copy_tree(branch_data.data_dir, url) > 0
    traj = TrajectoryConfig(horizon=8)
    local = DataPipeline(pipeline_config([cast_source(branch_data.data_dir)], tmp_path / "a", trajectory=traj),
                         train=False, metadata=True)
    remote = DataPipeline(pipeline_config([cast_source(url)], tmp_path / "b", trajectory=traj),
                          train=False, metadata=True)
    a, b = _batches(local), _batches(remote)
    assert sorted(a) == sorted(b)
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)


def test_missing_remote_data_dir_is_named(tmp_path, monkeypatch):
    epath_knows_ram(monkeypatch)
    url = f"{new_bucket()}/nothing"
    with pytest.raises(DatasetNotFoundError, match=url):
        DataPipeline(pipeline_config([cast_source(url)], tmp_path), train=False)
    with pytest.raises(fs.RemotePathError, match=rf"config.data.data_dir={url}: no such directory"):
        fs.check_dir(url, "config.data.data_dir")
