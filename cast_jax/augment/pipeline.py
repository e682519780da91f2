"""Runs the augmentation stages in order over one output folder, resumably; the manifest guards the folder.

    summary = run(config)   # config: configs/augment.py

``<out>/manifest.json`` records the config (less `RESUMABLE_FIELDS`) and the source trajectories of the
run that made the folder. A rerun with the same config and source resumes: every stage skips its
finished rows and the VLM answers come from ``<out>/vlm_answers``. Any other folder content, config or
source is refused before any work, and nothing is overwritten.
"""

from __future__ import annotations

import contextlib
import json
import os
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import ml_collections

from cast_jax.augment import ingest, report, stages, write
from cast_jax.augment.rows import RowLog
from cast_jax.augment.vlm import AnswerStore, CachedBackend, NoisyOracleBackend, OracleBackend, ValidatingBackend
from cast_jax.errors import ConfigError, InputError
from cast_jax.policies import AtomicPolicy

MANIFEST = "manifest.json"
MANIFEST_FORMAT = "cast_jax.augment.manifest/1"
ROWS_DIR = "rows"
ANSWERS_DIR = "vlm_answers"
# Fields that do not change what is produced: a resume may set them differently.
RESUMABLE_FIELDS: tuple[str, ...] = ("out", "progress", "vlm.batch_size")
BACKENDS = ("oracle", "noisy_oracle")


class OutputFolderError(InputError, FileExistsError):
    """`out` holds another run's data, another config's or something else."""


def check_config(c: ml_collections.ConfigDict) -> None:
    """Raises ConfigError naming the first field that cannot work."""
    for field in ("src", "out", "atomic_policy", "name"):
        if not c[field]:
            raise ConfigError(f"--config.{field} is required")
    checks = [
        ("on_bad", c.on_bad in ("error", "skip"), "error or skip"),
        ("describe_every", c.describe_every >= 1, ">= 1"),
        ("window_min", 1 <= c.window_min <= c.window_max, "1 <= window_min <= window_max"),
        ("windows_per_trajectory", c.windows_per_trajectory >= 1, ">= 1"),
        ("counterfactual_prefix", c.counterfactual_prefix >= -1, ">= 0, or -1 for the window start"),
        ("val_fraction", 0.0 <= c.val_fraction < 1.0, "in [0, 1)"),
        ("vlm.backend", c.vlm.backend in BACKENDS, " or ".join(BACKENDS)),
        ("vlm.batch_size", c.vlm.batch_size >= 1, ">= 1"),
    ]
    for field, ok, expected in checks:
        if not ok:
            value = c.vlm[field[4:]] if field.startswith("vlm.") else c[field]
            raise ConfigError(f"--config.{field}={value!r}: expected {expected}")


def manifest(config: ml_collections.ConfigDict, src: Path, found: list[tuple[str, Path]]) -> dict[str, Any]:
    fields = config.to_dict()
    for dotted in RESUMABLE_FIELDS:
        *parents, leaf = dotted.split(".")
        node = fields
        for key in parents:
            node = node[key]
        node.pop(leaf)
    return {"format": MANIFEST_FORMAT, "config": fields, "src": str(src),
            "trajectories": [traj_id for traj_id, _ in found]}


def _differences(old: Any, new: Any, prefix: str = "") -> list[str]:
    if isinstance(old, dict) and isinstance(new, dict):
        return [d for k in sorted(set(old) | set(new))
                for d in _differences(old.get(k), new.get(k), f"{prefix}.{k}" if prefix else k)]
    return [] if old == new else [f"{prefix}: {old!r} there, {new!r} now"]


def check_output(out: Path, expected: dict[str, Any]) -> bool:
    """True when `out` is this run's folder to resume, False when it is new or empty; raises otherwise."""
    if not out.exists():
        return False
    if not out.is_dir():
        raise OutputFolderError(f"--config.out={out}: not a folder")
    path = out / MANIFEST
    if not path.is_file():
        if any(out.iterdir()):
            raise OutputFolderError(f"--config.out={out}: holds files but no {MANIFEST}: not an augmentation "
                                    "run's folder; choose a new or empty folder")
        return False
    try:
        found = json.loads(path.read_text())
    except ValueError as e:
        raise OutputFolderError(f"{path}: unreadable ({e})") from e
    differences = _differences(found, expected)
    if differences:
        raise OutputFolderError(f"--config.out={out} holds another run's data ({path} differs: "
                                + "; ".join(differences[:5]) + "); choose a new folder or the same config")
    return True


def backend(config: ml_collections.ConfigDict, src: Path) -> ValidatingBackend:
    if config.vlm.backend == "noisy_oracle":
        inner = NoisyOracleBackend(config.vlm.accuracy_hindsight, config.vlm.accuracy_counterfactual,
                                   config.vlm.seed, root=src)
    else:
        inner = OracleBackend(root=src)
    return ValidatingBackend(inner)


def _write_json(path: Path, value: Any) -> None:
    tmp = path.with_suffix(".tmp")
    with tmp.open("w") as f:
        f.write(json.dumps(value, indent=2, sort_keys=True) + "\n")
        f.flush()
        os.fsync(f.fileno())
    tmp.replace(path)


@contextlib.contextmanager
def _timed(seconds: dict[str, float], name: str) -> Iterator[None]:
    start = time.perf_counter()
    yield
    seconds[name] = time.perf_counter() - start


def run(config: ml_collections.ConfigDict) -> dict[str, Any]:
    """Runs (or resumes) every stage; returns the report plus this run's "vlm" counters, "rows_written" and
    "seconds" (wall time of each stage, then "write" and "report"; not in report.json, which a rerun must
    leave byte for byte)."""
    check_config(config)
    src, out = Path(config.src).resolve(), Path(config.out).resolve()
    found = ingest.discover(src)
    expected = manifest(config, src, found)
    check_output(out, expected)
    policy = AtomicPolicy.load(config.atomic_policy)  # RunNotFoundError: missing or not an atomic run
    out.mkdir(parents=True, exist_ok=True)
    _write_json(out / MANIFEST, expected)

    logs = {stage: RowLog(out / ROWS_DIR / f"{stage}.jsonl") for stage in stages.STAGES}
    vlm_backend = backend(config, src)
    seconds: dict[str, float] = {}
    with AnswerStore(out / ANSWERS_DIR, vlm_backend.name) as store:
        vlm = CachedBackend(vlm_backend, store, batch_size=config.vlm.batch_size)
        ctx = stages.Context(config, out, vlm, policy, logs)
        for name, stage in (("ingest", lambda c: stages.ingest(c, found)),
                            ("decompose", stages.decompose_stage), ("describe", stages.describe),
                            ("summarize", stages.summarize), ("filter", stages.filter_stage),
                            ("counterfactual", stages.counterfactual), ("actions", stages.actions)):
            with _timed(seconds, name):
                stage(ctx)
    with _timed(seconds, "write"):
        counts = write.write(ctx)
    with _timed(seconds, "report"):
        summary = report.write(ctx, counts)
    summary["vlm"] = {"calls": vlm.calls, "requests_sent": vlm.requests_sent, "cache_hits": vlm.cache_hits}
    summary["rows_written"] = {stage: log.written for stage, log in logs.items()}
    summary["seconds"] = seconds
    return summary
