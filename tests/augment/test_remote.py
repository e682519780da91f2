"""A remote --config.src and --config.out (ram://, standing in for gs://): the pipeline works in local staging
folders, and the bucket ends up with the same dataset and rows as a local run; a rerun resumes from what the
bucket holds and writes no row again; a missing remote src is named before anything runs."""

from __future__ import annotations

import pytest

from cast_jax import cli, fs
from cast_jax.augment.__main__ import main
from tests.augment.conftest import augment_args, digest, rows
from tests.remote_fs import new_bucket


def _remote_digest(url: str, tmp_path) -> dict[str, str]:
    local = tmp_path / "pulled"
    fs.copy_tree(url, local)
    return digest(local)


@pytest.mark.slow
def test_remote_src_and_out_match_a_local_run(src, atomic_run, augmented, tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("CAST_JAX_STAGING_DIR", str(tmp_path / "staging"))
    bucket = new_bucket()
    assert fs.copy_tree(src, f"{bucket}/data") > 0
    assert cli.run(main, augment_args(f"{bucket}/data", f"{bucket}/out", atomic_run)) == 0
    assert f"dataset: {bucket}/out/tfds/" in capsys.readouterr().out
    reference = digest(augmented)
    remote = _remote_digest(f"{bucket}/out", tmp_path)
    # Every stage's rows are the same bytes; the dataset has the same files, whose episodes differ only in the
    # source file paths they record (the staged folder's, not the local run's).
    assert sorted(remote) == sorted(reference)
    same = [k for k in reference if k.startswith("rows/")]
    assert same and {k: remote[k] for k in same} == {k: reference[k] for k in same}
    staged = str(tmp_path / "staging" / "src")
    records = [k for k in remote if k.startswith("tfds/") and ".tfrecord" in k]
    assert records and all(staged.encode() in fs.read_bytes(f"{bucket}/out/{k}") for k in records)
    # A rerun in a fresh staging folder (another machine) resumes from the bucket: no row is made again.
    monkeypatch.setenv("CAST_JAX_STAGING_DIR", str(tmp_path / "elsewhere"))
    assert cli.run(main, augment_args(f"{bucket}/data", f"{bucket}/out", atomic_run)) == 0
    assert "; rows written: 0" in capsys.readouterr().out
    assert rows(tmp_path / "elsewhere" / "out" / next(p.name for p in (tmp_path / "elsewhere" / "out").iterdir()),
                "describe") == rows(augmented, "describe")


def test_missing_remote_src_is_named(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("CAST_JAX_STAGING_DIR", str(tmp_path / "staging"))
    bucket = new_bucket()
    assert cli.run(main, augment_args(f"{bucket}/nothing", str(tmp_path / "out"), "unused")) == 2
    assert f"error: --config.src={bucket}/nothing: no such directory" in capsys.readouterr().err
