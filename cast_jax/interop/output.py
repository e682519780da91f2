"""Where an export writes: a new folder that appears complete or not at all, and never over anything."""

from __future__ import annotations

import contextlib
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path


def check_fresh(out: str | Path) -> Path:
    """`out` as a Path; FileExistsError (naming it) when it exists and is not an empty folder."""
    path = Path(out)
    if path.exists() and (not path.is_dir() or any(path.iterdir())):
        raise FileExistsError(f"--out={out} exists and is not empty; the export writes a new folder and overwrites "
                              "nothing: name another --out or remove this one")
    return path


@contextlib.contextmanager
def staged_output(out: str | Path) -> Iterator[Path]:
    """Yields a temporary folder beside `out` that becomes `out` when the block returns; removed if it raises,
    so a failed or interrupted export leaves no half-written `out`."""
    path = check_fresh(out)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".partial", dir=path.parent))
    try:
        yield tmp
        check_fresh(out)  # nothing appeared there meanwhile
        tmp.replace(path)  # rename(2) also replaces an empty folder
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
