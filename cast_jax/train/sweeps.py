"""Sweeps as lists of override dicts, built from two combinators (as in big_vision / XManager sweeps).

    sweep("optimizer.lr", [1e-4, 3e-4])                       -> [{"optimizer.lr": 1e-4}, {"optimizer.lr": 3e-4}]
    product(sweep("a", [1, 2]), sweep("b", [3, 4]))           -> 4 runs: every combination
    zip_runs(sweep("a", [1, 2]), sweep("b", [3, 4]))          -> 2 runs: {a: 1, b: 3}, {a: 2, b: 4}

A sweep file (configs/sweeps/*.py) defines ``get_sweep() -> list[dict[str, Any]]``; launch/sweep.py turns
each entry into one run of ``python -m cast_jax.train`` with its own workdir.
"""

from __future__ import annotations

import importlib.util
import itertools
import re
from collections.abc import Sequence
from pathlib import Path
from typing import Any

Run = dict[str, Any]


def sweep(key: str, values: Sequence[Any]) -> list[Run]:
    return [{key: v} for v in values]


def product(*axes: list[Run]) -> list[Run]:
    """Every combination of one entry per axis (later axes vary fastest)."""
    runs = []
    for combo in itertools.product(*axes):
        merged: Run = {}
        for part in combo:
            _merge(merged, part)
        runs.append(merged)
    return runs


def zip_runs(*axes: list[Run]) -> list[Run]:
    """Entry i of every axis together; the axes must have the same length."""
    lengths = {len(a) for a in axes}
    if len(lengths) > 1:
        raise ValueError(f"zip_runs needs axes of one length, got lengths {sorted(lengths)}")
    runs = []
    for parts in zip(*axes, strict=True):
        merged: Run = {}
        for part in parts:
            _merge(merged, part)
        runs.append(merged)
    return runs


def _merge(into: Run, part: Run) -> None:
    clash = set(into) & set(part)
    if clash:
        raise ValueError(f"a sweep sets {sorted(clash)} twice in one run")
    into.update(part)


def run_name(run: Run) -> str:
    """A folder-safe name, e.g. {"optimizer.lr": 0.0003, "seed": 1} -> "optimizer.lr=0.0003,seed=1"."""
    text = ",".join(f"{k}={v}" for k, v in sorted(run.items()))
    return re.sub(r"[^A-Za-z0-9._=,+-]", "_", text) or "default"


def load_sweep(path: str | Path) -> list[Run]:
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"sweep file not found: {path}")
    spec = importlib.util.spec_from_file_location(f"_cast_jax_sweep_{path.stem}", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    if not hasattr(module, "get_sweep"):
        raise ValueError(f"{path} defines no get_sweep()")
    runs = module.get_sweep()
    names = [run_name(r) for r in runs]
    if len(set(names)) != len(names):
        raise ValueError(f"{path}: two runs of the sweep have the same overrides")
    return runs
