"""Fixtures for the augmentation tests, made once per session: tiny generated trajectories and one uninterrupted
pipeline run over them with the session's tiny atomic policy (`atomic_run`, tests/conftest.py), the reference
that resumed runs must equal byte for byte.

The session's XLA compilation cache (tests/conftest.py) is shared with the pipeline subprocesses it starts, so
the atomic policy's sampling step is compiled once.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

import pytest

from cast_jax import cli
from cast_jax.augment.__main__ import main
from cast_jax.sim.generate import generate

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="session")
def trajectories(tmp_path_factory: pytest.TempPathFactory) -> list[Path]:
    """Three 32-pixel trajectories of 30-50 frames, one per world kind (long enough for 10-frame windows)."""
    out = tmp_path_factory.mktemp("augment_data")
    return generate(out / "data", num_trajectories=3, seed=11, image_size=32, min_frames=30, max_frames=50,
                    progress=False)


@pytest.fixture(scope="session")
def src(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Four 32-pixel generated trajectories of 30-50 frames (GNM layout plus scene.json)."""
    root = tmp_path_factory.mktemp("augment_src") / "data"
    generate(root, num_trajectories=4, seed=11, image_size=32, min_frames=30, max_frames=50, progress=False)
    return root


def augment_args(src: Path, out: Path, policy: str | Path, *extra: str) -> list[str]:
    return ["--config=augment:tiny", f"--config.src={src}", f"--config.out={out}",
            "--config.vlm.backend=oracle", f"--config.atomic_policy={policy}", *extra]


@pytest.fixture(scope="session")
def augmented(src: Path, atomic_run: str, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The output folder of one uninterrupted run over `src` (read it, do not write into it)."""
    out = tmp_path_factory.mktemp("augment_reference") / "out"
    assert cli.run(main, augment_args(src, out, atomic_run)) == 0
    return out


def subprocess_env() -> dict[str, str]:
    return {**os.environ, "JAX_PLATFORMS": "cpu", "PYTHONPATH": str(REPO)}


def digest(folder: Path) -> dict[str, str]:
    """sha256 of every file under `folder` but the answer store's lock file."""
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file() and p.name != ".lock"}


def rows(out: Path, stage: str) -> dict[str, dict]:
    lines = (out / "rows" / f"{stage}.jsonl").read_text().splitlines()
    return {row["key"]: row for row in map(json.loads, lines)}
