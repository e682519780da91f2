"""One way to reach a user-given path, local or remote (gs://, s3://, ram://, ... as tf.io.gfile knows them).

Local paths go through the standard library; a path with a ``scheme://`` goes through tf.io.gfile, imported
only then (TensorFlow is heavy, and the light entry points never need it). Files are opened as seekable
binary file objects, so a reader takes what it needs from a large remote file (an 11 GB .npz's headers,
then one array at a time) instead of copying it first.

Every failure to reach a path raises `RemotePathError` naming the path, so entry points can check their
inputs before any compute and report them as one ``error: ...`` line.
"""

from __future__ import annotations

import os
import shutil
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import IO, Any

from cast_jax.errors import InputError

PathLike = str | os.PathLike


class RemotePathError(InputError, FileNotFoundError):
    """A path that does not exist, cannot be read or cannot be written (a missing object, a denied bucket)."""


def is_remote(path: PathLike) -> bool:
    """``scheme://...`` (gs://, s3://, ram://); a plain or ``~`` path is local."""
    return "://" in str(path)


def _gfile() -> Any:
    import tensorflow as tf

    return tf.io.gfile


def _local(path: PathLike) -> Path:
    return Path(path).expanduser()


def join(base: PathLike, *parts: str) -> str:
    """`base`/`parts` as a string; remote URLs keep their ``//``."""
    if is_remote(base):
        return "/".join([str(base).rstrip("/"), *(p.strip("/") for p in parts)])
    return str(_local(base).joinpath(*parts))


def exists(path: PathLike) -> bool:
    return _gfile().exists(str(path)) if is_remote(path) else _local(path).exists()


def isdir(path: PathLike) -> bool:
    return _gfile().isdir(str(path)) if is_remote(path) else _local(path).is_dir()


def isfile(path: PathLike) -> bool:
    if is_remote(path):
        return _gfile().exists(str(path)) and not _gfile().isdir(str(path))
    return _local(path).is_file()


def listdir(path: PathLike) -> list[str]:
    """Entry names (no trailing "/"), sorted."""
    if is_remote(path):
        return sorted(n.rstrip("/") for n in _gfile().listdir(str(path)))
    return sorted(os.listdir(_local(path)))


def makedirs(path: PathLike) -> None:
    if is_remote(path):
        _gfile().makedirs(str(path))
    else:
        _local(path).mkdir(parents=True, exist_ok=True)


def open_file(path: PathLike, mode: str = "rb") -> IO[Any]:
    """A file object (seekable when read): builtin open, or tf.io.gfile.GFile for a remote path."""
    return _gfile().GFile(str(path), mode) if is_remote(path) else open(_local(path), mode)


def read_bytes(path: PathLike) -> bytes:
    with open_file(path, "rb") as f:
        return f.read()


def read_text(path: PathLike) -> str:
    return read_bytes(path).decode()


def write_bytes(path: PathLike, data: bytes) -> None:
    with open_file(path, "wb") as f:
        f.write(data)


def _reason(e: BaseException) -> str:
    text = str(getattr(e, "message", "") or e).strip().splitlines()
    return f"{type(e).__name__}: {text[0] if text else ''}"


def check_file(path: PathLike, what: str) -> None:
    """Raises RemotePathError unless `path` is a file whose first byte can be read (checks access up front)."""
    try:
        if not isfile(path):
            raise RemotePathError(f"{what}={path}: no such file")
        with open_file(path, "rb") as f:
            f.read(1)
    except RemotePathError:
        raise
    except Exception as e:  # tf.errors.{PermissionDenied,NotFound,...}Error, OSError: all mean "cannot read"
        raise RemotePathError(f"{what}={path}: cannot be read ({_reason(e)})") from e


def check_dir(path: PathLike, what: str) -> None:
    """Raises RemotePathError unless `path` is a directory that can be listed."""
    try:
        if not isdir(path):
            raise RemotePathError(f"{what}={path}: no such directory")
        listdir(path)
    except RemotePathError:
        raise
    except Exception as e:
        raise RemotePathError(f"{what}={path}: cannot be listed ({_reason(e)})") from e


def check_writable(path: PathLike, what: str) -> None:
    """Creates `path` if needed and writes, then deletes, a probe file in it (a denied bucket fails here)."""
    probe = join(path, f".cast_jax_write_probe_{uuid.uuid4().hex}")
    try:
        makedirs(path)
        write_bytes(probe, b"")
        remove(probe)
    except Exception as e:
        raise RemotePathError(f"{what}={path}: cannot be written ({_reason(e)})") from e


def remove(path: PathLike) -> None:
    if is_remote(path):
        _gfile().remove(str(path))
    else:
        _local(path).unlink()


def walk_files(root: PathLike) -> Iterator[str]:
    """Paths relative to `root` of every file under it."""
    if is_remote(root):
        for directory, _, files in _gfile().walk(str(root)):
            rel = str(directory)[len(str(root).rstrip("/")):].strip("/")
            yield from (f"{rel}/{f}" if rel else f for f in files)
    else:
        base = _local(root)
        yield from (str(p.relative_to(base)) for p in sorted(base.rglob("*")) if p.is_file())


def copy_tree(src: PathLike, dst: PathLike) -> int:
    """Copies every file under `src` to the same place under `dst` (either may be remote), in 16 MiB
    pieces; returns the number of files. Used where a tool can only write a local folder (an HF export)."""
    count = 0
    for rel in walk_files(src):
        target = join(dst, rel)
        makedirs(target.rpartition("/")[0] if is_remote(target) else os.path.dirname(target))
        with open_file(join(src, rel), "rb") as fin, open_file(target, "wb") as fout:
            shutil.copyfileobj(fin, fout, 16 * 2**20)
        count += 1
    return count
