"""Remote `--config.src` / `--config.out` (gs://... or any tf.io.gfile filesystem) for the augmentation pipeline.

The pipeline reads trajectories as many small files and resumes by appending to its row logs and answer
store in place, which object stores cannot do. So a remote src is mirrored into a local staging folder
(only files not already there with the same size are fetched), and a remote out is worked on in a local
folder: pulled first (so a rerun resumes from what the bucket holds), pushed back after the run, also when
it fails (the answers received so far are paid for). Each remote URL has one fixed staging folder, under
$CAST_JAX_STAGING_DIR (default ~/.cache/cast_jax/staging), so reruns see the same local paths.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
from collections.abc import Iterator
from pathlib import Path

import ml_collections

from cast_jax import fs


def staging_root() -> Path:
    return Path(os.environ.get("CAST_JAX_STAGING_DIR", "~/.cache/cast_jax/staging")).expanduser()


def staging_dir(url: str, kind: str) -> Path:
    """The fixed local folder for `url` ("src" or "out"): <staging>/<kind>/<last part>-<hash of url>."""
    tail = url.rstrip("/").rpartition("/")[2] or "root"
    return staging_root() / kind / f"{tail}-{hashlib.sha256(url.encode()).hexdigest()[:12]}"


def mirror(src: str, dst: Path) -> int:
    """Copies the files under remote `src` that `dst` lacks (or holds with another size); returns how many."""
    count = 0
    for rel in fs.walk_files(src):
        local = dst / rel
        remote = fs.join(src, rel)
        if local.is_file() and local.stat().st_size == _size(remote):
            continue
        local.parent.mkdir(parents=True, exist_ok=True)
        tmp = local.with_name(local.name + ".part")
        with fs.open_file(remote, "rb") as fin, open(tmp, "wb") as fout:
            while chunk := fin.read(16 * 2**20):
                fout.write(chunk)
        tmp.replace(local)
        count += 1
    return count


def _size(path: str) -> int:
    import tensorflow as tf

    return int(tf.io.gfile.stat(path).length)


@contextlib.contextmanager
def staged(config: ml_collections.ConfigDict) -> Iterator[tuple[ml_collections.ConfigDict, dict[str, str]]]:
    """(`config` with a remote src / out replaced by their local staging folders, {"src"/"out": remote URL} of
    those replaced: the `origin` for pipeline.run's manifest); pushes out back on exit."""
    src, out = str(config.src), str(config.out)
    origin = {k: v for k, v in (("src", src), ("out", out)) if fs.is_remote(v)}
    if not origin:
        yield config, origin
        return
    local = ml_collections.ConfigDict(config.to_dict())
    if fs.is_remote(src):
        fs.check_dir(src, "--config.src")  # a missing or denied source is named before anything runs
        local.src = str(staging_dir(src, "src"))
        print(f"staging --config.src={src} in {local.src}: {mirror(src, Path(local.src))} files fetched", flush=True)
    if fs.is_remote(out):
        fs.check_writable(out, "--config.out")
        local.out = str(staging_dir(out, "out"))
        print(f"working in {local.out} for --config.out={out}: {mirror(out, Path(local.out))} files fetched",
              flush=True)
    local.lock()
    try:
        yield local, origin
    finally:
        if fs.is_remote(out):
            print(f"copying {local.out} to {out}: {fs.copy_tree(local.out, out)} files", flush=True)
