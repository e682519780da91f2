"""tf.io.gfile's in-memory ``ram://`` filesystem as a stand-in for gs:// in tests (no network).

tf.io.gfile reads ram:// as it is. etils epath (used by TFDS, Orbax's paths, the metrics writer) knows only
gs://, s3://, az:// and hf://, each through the same tf.io.gfile backend when TensorFlow is installed;
`epath_knows_ram` registers ram:// the way epath registers gs://, so every epath user reaches it too.
"""

from __future__ import annotations

import uuid

import pytest
from etils.epath import gpath, register


def epath_knows_ram(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(gpath, "_URI_PREFIXES", (*gpath._URI_PREFIXES, "ram://"))
    monkeypatch.setattr(gpath, "_URI_SCHEMES", gpath._URI_SCHEMES | {"ram"})
    monkeypatch.setitem(gpath._URI_MAP_ROOT, "ram://", "/ram/")
    monkeypatch.setitem(gpath._PREFIX_TO_BACKEND, "ram", gpath._PREFIX_TO_BACKEND["gs"])
    monkeypatch.setitem(register._URI_PREFIXES_TO_CLS, "ram://", gpath.PosixGPath)


def new_bucket(name: str = "bucket") -> str:
    """A fresh ram:// root (the filesystem lives as long as the process)."""
    return f"ram://{name}-{uuid.uuid4().hex[:8]}"
