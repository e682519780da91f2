"""Orbax checkpoints of a run: the train state plus everything needed to resume it or use it later.

Layout: ``<workdir>/checkpoints/<step>/{state, meta}`` (cast_jax/policies/checkpoint.py reads it for inference).
`state` is the TrainState (sharded arrays, written
by every process as Orbax requires); `meta` is one JSON object::

    {"step": int, "config": <the run's full config>, "task": <Task.metadata(): dataset statistics,
     tokenizer and action-bin specs, model config>, "data_state": [<DataStream.get_state()> per process]}

Orbax writes each checkpoint into a temporary folder and renames it when every process has finished
(on gs:// it writes a commit marker instead), so `latest_step` never returns a half-written checkpoint.
The same code path serves local folders and gs:// URLs.
"""

from __future__ import annotations

import json
import signal
from typing import Any

import jax
import ml_collections
import numpy as np
import orbax.checkpoint as ocp
from jax.experimental import multihost_utils

from cast_jax.errors import ConfigError
from cast_jax.policies.checkpoint import checkpoint_dir

# Fields a resumed run may change: where and how often it logs and saves, how long it runs, its mesh.
# Every other field must equal the stored one (it would change the model, the data or the optimizer).
RESUMABLE_CHANGES = ("workdir", "num_steps", "log_interval", "eval_interval", "save_interval", "mesh", "checkpoint",
                     "metrics", "eval", "cache_dir", "init_from")


def make_manager(workdir: str, checkpoint: ml_collections.ConfigDict) -> ocp.CheckpointManager:
    """keep the last `checkpoint.keep` checkpoints, plus every step divisible by `checkpoint.keep_every`."""
    options = ocp.CheckpointManagerOptions(
        max_to_keep=checkpoint.keep,
        keep_period=checkpoint.keep_every or None,
        enable_async_checkpointing=checkpoint.async_save,
        cleanup_tmp_directories=True,
        create=True,
    )
    return ocp.CheckpointManager(checkpoint_dir(workdir), options=options)


def gather_json(obj: Any) -> list[Any]:
    """Every process's JSON-serializable `obj`, in process order (a collective: all processes must call)."""
    if jax.process_count() == 1:
        return [obj]
    data = np.frombuffer(json.dumps(obj).encode(), np.uint8)
    lengths = np.asarray(multihost_utils.process_allgather(np.asarray([data.size], np.int32))).reshape(-1)
    padded = np.zeros(int(lengths.max()), np.uint8)
    padded[: data.size] = data
    everything = np.asarray(multihost_utils.process_allgather(padded))
    return [json.loads(bytes(row[:n]).decode()) for row, n in zip(everything, lengths, strict=True)]


def save(manager: ocp.CheckpointManager, step: int, state: Any, config: ml_collections.ConfigDict,
         task_metadata: dict[str, Any], data_state: dict[str, Any], force: bool = False) -> bool:
    """Starts an (async) save of `state` at `step`; returns whether one was started."""
    meta = {"step": step, "config": config_to_json(config), "task": task_metadata,
            "data_state": gather_json(data_state)}
    return manager.save(step, args=ocp.args.Composite(state=ocp.args.StandardSave(state),
                                                      meta=ocp.args.JsonSave(meta)), force=force)


def restore_state(manager: ocp.CheckpointManager, step: int, target: Any) -> Any:
    """The state at `step`, laid out as `target` (ShapeDtypeStructs with shardings): a different mesh reshards."""
    return manager.restore(step, args=ocp.args.Composite(state=ocp.args.StandardRestore(target)))["state"]


def config_to_json(config: ml_collections.ConfigDict) -> dict[str, Any]:
    return json.loads(config.to_json_best_effort())


def _flatten(d: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flatten(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def check_compatible(stored: dict[str, Any], config: ml_collections.ConfigDict, workdir: str) -> None:
    """Raises ConfigError naming every field that differs from the stored run's (beyond RESUMABLE_CHANGES)."""
    old, new = _flatten(stored), _flatten(config_to_json(config))
    free = lambda key: key.split(".")[0] in RESUMABLE_CHANGES
    diffs = [f"  {k}: stored {old.get(k, '<absent>')!r}, now {new.get(k, '<absent>')!r}"
             for k in sorted(set(old) | set(new)) if not free(k) and old.get(k) != new.get(k)]
    if diffs:
        raise ConfigError(
            f"{workdir} holds a run with a different config; resuming it with this one would mix two runs:\n"
            + "\n".join(diffs) + "\nUse a new --config.workdir, or the stored values."
        )


class PreemptionWatch:
    """Tells the loop when to save and stop: SIGTERM (a TPU preemption notice, `kill`) on one process; on
    several, JAX's preemption sync point (all processes agree on the same step)."""

    def __init__(self):
        self._signalled = False
        self._previous = None
        if jax.process_count() == 1:
            self._previous = signal.signal(signal.SIGTERM, self._handle)

    def _handle(self, signum, frame):
        del signum, frame
        self._signalled = True

    def reached(self, step: int) -> bool:
        if jax.process_count() == 1:
            return self._signalled
        return multihost_utils.reached_preemption_sync_point(step)

    def close(self) -> None:
        if self._previous is not None:
            signal.signal(signal.SIGTERM, self._previous)
            self._previous = None
