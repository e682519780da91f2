"""Output folders: created fresh, never written into when they already hold something."""

from __future__ import annotations

from pathlib import Path


def prepare_output_dir(out_dir: str | Path) -> Path:
    """Create `out_dir`, refusing one that already holds anything (nothing is overwritten)."""
    out = Path(out_dir)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise FileExistsError(
            f"output folder {out} already exists and is not empty; choose a new or empty folder"
        )
    out.mkdir(parents=True, exist_ok=True)
    return out
