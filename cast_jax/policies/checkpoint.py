"""A run's checkpoints as inference reads them: the layout, the metadata and the inference parameters.

Layout (written by cast_jax/train/checkpoints.py): ``<workdir>/checkpoints/<step>/{state, meta}``, `meta`
being ``{"step", "config", "task": <the task's metadata>, "data_state"}``. Inference restores only the
parameters it samples with (`inference_params_key`: the EMA ones when the run kept an EMA and evaluated
with it, as the trainer's evaluation does), never the optimizer state: at 3B that is a third of the memory.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Mapping
from typing import Any

import jax
import orbax.checkpoint as ocp
from etils import epath

from cast_jax.errors import InputError


class RunNotFoundError(InputError, FileNotFoundError):
    """A workdir without the checkpoint asked for."""


def checkpoint_dir(workdir: str) -> epath.Path:
    # Orbax needs absolute paths; a local workdir given relative to the current folder is made absolute here.
    workdir = str(workdir)
    root = workdir if "://" in workdir else os.path.abspath(os.path.expanduser(workdir))
    return epath.Path(root) / "checkpoints"


def restore_meta(manager: ocp.CheckpointManager, step: int) -> dict[str, Any]:
    return manager.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))["meta"]


def inference_params_key(config: Mapping[str, Any]) -> str:
    """"ema" or "params": the one rule for which parameters a run acts (and evaluates) with."""
    uses_ema = config["optimizer"]["ema_decay"] > 0 and config["eval"]["use_ema"]
    return "ema" if uses_ema else "params"


@dataclasses.dataclass(frozen=True)
class RunCheckpoint:
    """One checkpoint of a run, opened read-only: its step, config (JSON) and the task's metadata."""

    workdir: str
    step: int
    config: dict[str, Any]
    metadata: dict[str, Any]

    def restore_params(self, abstract_params: Any) -> Any:
        """The inference parameters laid out like `abstract_params` (ShapeDtypeStructs), on the first device."""
        key = inference_params_key(self.config)
        device = jax.sharding.SingleDeviceSharding(jax.devices()[0])
        target = {key: jax.tree.map(lambda a: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=device),
                                    abstract_params)}
        with _manager(self.workdir) as manager:
            restored = manager.restore(self.step, args=ocp.args.Composite(state=ocp.args.PyTreeRestore(
                item=target, restore_args=ocp.checkpoint_utils.construct_restore_args(target),
                partial_restore=True)))
        return restored["state"][key]


def _manager(workdir: str) -> ocp.CheckpointManager:
    return ocp.CheckpointManager(checkpoint_dir(workdir), options=ocp.CheckpointManagerOptions(read_only=True))


def open_run(workdir: str | epath.PathLike, step: int | None = None) -> RunCheckpoint:
    """Checkpoint `step` (default: the latest complete one) of the run in `workdir`."""
    workdir = str(workdir)
    with _manager(workdir) as manager:
        steps = manager.all_steps()
        if not steps:
            raise RunNotFoundError(
                f"no checkpoint in {workdir} (no complete step under {checkpoint_dir(workdir)}); train with "
                f"`python -m cast_jax.train --config=NAME[:VARIANT] --config.workdir={workdir}` first, or pass the "
                "workdir of a trained run")
        if step is None:
            step = max(steps)
        elif step not in steps:
            raise RunNotFoundError(f"{workdir}: no checkpoint for step {step}; available: {sorted(steps)}")
        meta = restore_meta(manager, step)
    return RunCheckpoint(workdir, step, meta["config"], meta["task"])
