"""Runs the augmentation stages in order over one output folder, resumably; the manifest guards the folder.

    summary = run(config)   # config: configs/augment.py

``<out>/manifest.json`` records the config (less `RESUMABLE_FIELDS`) and the source trajectories of the
run that made the folder. A rerun with the same config and source resumes: every stage skips its
finished rows and the VLM answers come from ``<out>/vlm_answers``. Any other folder content, config or
source is refused before any work, and nothing is overwritten.
"""

from __future__ import annotations

import collections
import contextlib
import json
import os
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import ml_collections

from cast_jax import outputs
from cast_jax.augment import actions, backends, ingest, report, stages, write
from cast_jax.augment.rows import RowLog
from cast_jax.augment.vlm import STAGES as VLM_STAGES
from cast_jax.augment.vlm import AnswerStore, CachedBackend, RequestsFailed
from cast_jax.augment.vlm.pricing import CostGuard
from cast_jax.augment.vlm.store import FAILURES
from cast_jax.errors import ConfigError, InputError

MANIFEST = "manifest.json"
MANIFEST_FORMAT = "cast_jax.augment.manifest/1"
ROWS_DIR = "rows"
ANSWERS_DIR = "vlm_answers"
# Fields that do not change what is produced: a resume may set them differently.
# Throughput, retry and spending settings of network backends change how answers are fetched, not which.
RESUMABLE_FIELDS: tuple[str, ...] = (
    "out", "progress", "vlm.batch_size", "vlm.api_key_file", "vlm.max_cost_usd", "vlm.concurrency", "vlm.rpm",
    "vlm.tpm", "vlm.max_attempts", "vlm.retry_base_s", "vlm.max_reasks", "vlm.timeout_s", "vlm.poll_s",
    "vlm.price_input_per_mtok", "vlm.price_output_per_mtok")
# Fields added after folders were made without them: the manifest records one only where it differs from this
# value, which is what the older folders ran with, so they still resume.
LATER_FIELDS: dict[str, Any] = {"decision_stride": 0, "mirror_episodes": False, "keep_source_split": False}


class OutputFolderError(InputError, FileExistsError):
    """`out` holds another run's data, another config's or something else."""


def check_config(c: ml_collections.ConfigDict) -> None:
    """Raises ConfigError naming the first field that cannot work."""
    for field in ("src", "out", "name"):
        if not c[field]:
            raise ConfigError(f"--config.{field} is required")
    actions.check(c)
    checks = [
        ("on_bad", c.on_bad in ("error", "skip"), "error or skip"),
        ("describe_every", c.describe_every >= 1, ">= 1"),
        ("window_min", 1 <= c.window_min <= c.window_max, "1 <= window_min <= window_max"),
        ("windows_per_trajectory", c.windows_per_trajectory >= 1, ">= 1"),
        ("counterfactual_prefix", c.counterfactual_prefix >= -1, ">= 0, or -1 for the window start"),
        ("future_steps", c.future_steps >= 0, ">= 0"),
        ("decision_stride", c.decision_stride >= 0, ">= 0 (0: segment starts only)"),
        ("val_fraction", 0.0 <= c.val_fraction < 1.0, "in [0, 1)"),
    ]
    for field, ok, expected in checks:
        if not ok:
            raise ConfigError(f"--config.{field}={c[field]!r}: expected {expected}")
    backends.check(c)


def manifest(config: ml_collections.ConfigDict, src: Path, found: list[tuple[str, Path]],
             origin: dict[str, str] | None = None) -> dict[str, Any]:
    """What identifies a run's output folder. `origin`: the remote src / out URLs a staged run stands for
    (cast_jax.augment.remote), recorded instead of the local staging folders, so another machine resumes."""
    fields = config.to_dict()
    for key, url in (origin or {}).items():
        if key in fields:
            fields[key] = url
    src = (origin or {}).get("src", src)
    for dotted in RESUMABLE_FIELDS:
        *parents, leaf = dotted.split(".")
        node = fields
        for key in parents:
            node = node[key]
        node.pop(leaf)
    for field, value in LATER_FIELDS.items():
        if fields.get(field) == value:
            fields.pop(field)
    return {"format": MANIFEST_FORMAT, "config": fields, "src": str(src),
            "trajectories": [traj_id for traj_id, _ in found]}


def _differences(old: Any, new: Any, prefix: str = "") -> list[str]:
    if isinstance(old, dict) and isinstance(new, dict):
        return [d for k in sorted(set(old) | set(new))
                for d in _differences(old.get(k), new.get(k), f"{prefix}.{k}" if prefix else k)]
    return [] if old == new else [f"{prefix}: {old!r} there, {new!r} now"]


def check_output(out: Path, expected: dict[str, Any]) -> bool:
    """True when `out` is this run's folder to resume, False when it is new or empty; raises otherwise."""
    found = outputs.read_manifest(out, MANIFEST, label=f"--config.out={out}", what="an augmentation run's folder",
                                  error=OutputFolderError)
    if found is None:
        return False
    differences = _differences(found, expected)
    if differences:
        raise OutputFolderError(f"--config.out={out} holds another run's data ({out / MANIFEST} differs: "
                                + "; ".join(differences[:5]) + "); choose a new folder or the same config")
    return True


def write_json(path: Path, value: Any) -> None:
    """Writes `value` as sorted, indented JSON through a temporary file, so a killed run leaves no half file."""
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


def run(config: ml_collections.ConfigDict, origin: dict[str, str] | None = None) -> dict[str, Any]:
    """Runs (or resumes) every stage; returns the report plus this run's "vlm" counters, "rows_written" and
    "seconds" (wall time of each stage, then "write" and "report"; not in report.json, which a rerun must
    leave byte for byte). `origin`: see `manifest`."""
    check_config(config)
    src, out = Path(config.src).resolve(), Path(config.out).resolve()
    found = ingest.discover(src)
    expected = manifest(config, src, found, origin)
    check_output(out, expected)
    action_source = actions.make_source(config)  # RunNotFoundError: a missing atomic run, or not an atomic run
    out.mkdir(parents=True, exist_ok=True)
    write_json(out / MANIFEST, expected)

    logs = {stage: RowLog(out / ROWS_DIR / f"{stage}.jsonl") for stage in stages.STAGES}
    guard = CostGuard(config.vlm.max_cost_usd)
    vlm_backend = backends.make(config, src, out / ANSWERS_DIR, guard)
    seconds: dict[str, float] = {}
    with AnswerStore(out / ANSWERS_DIR, vlm_backend.name) as store:
        vlm = CachedBackend(vlm_backend, store, batch_size=config.vlm.batch_size)
        if config.vlm.max_cost_usd > 0:  # the budget bounds the folder's spend, reruns included
            guard.spent = vlm.usage(VLM_STAGES)["cost_usd"] or 0.0
        ctx = stages.Context(config, out, vlm, action_source, logs)
        for name, stage in (("ingest", lambda c: stages.ingest(c, found)),
                            ("decompose", stages.decompose_stage), ("describe", stages.describe),
                            ("summarize", stages.summarize), ("filter", stages.filter_stage),
                            ("counterfactual", stages.counterfactual), ("actions", stages.actions)):
            failed = vlm.failed
            with _timed(seconds, name):
                stage(ctx)
            if vlm.failed > failed:
                raise unanswered(store, name, vlm.failed - failed)
        with _timed(seconds, "write"):
            counts = write.write(ctx)
        with _timed(seconds, "report"):
            summary = report.write(ctx, counts)
    summary["vlm"] = {"calls": vlm.calls, "requests_sent": vlm.requests_sent, "cache_hits": vlm.cache_hits}
    summary["rows_written"] = {stage: log.written for stage, log in logs.items()}
    summary["seconds"] = seconds
    return summary


def unanswered(store: AnswerStore, stage: str, count: int) -> RequestsFailed:
    """The error that ends a run whose stage left requests unanswered (after finishing all the others)."""
    records = [r for r in store.outstanding_failures() if r["stage"] == stage]
    kinds = collections.Counter(str(r["kind"]) for r in records)
    example = f" (e.g. {records[-1]['reason']})" if records else ""
    return RequestsFailed(
        f"{count} {stage} requests got no answer: " + ", ".join(f"{n} {k}" for k, n in sorted(kinds.items()))
        + f"{example}; reasons in {store.root / FAILURES}. Every answer received is stored: rerun the same "
        "command to ask only these again")
