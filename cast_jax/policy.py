"""Using a trained run: ``policy = cast_jax.policy.load(workdir); policy.act(image, instruction)``.

`load` rebuilds the run's task from what its checkpoint stored (config, dataset statistics, tokenizer,
action bins), so serving preprocesses exactly as training did, and restores only the parameters (the EMA
ones when the run kept an EMA and evaluated with it), never the optimizer state.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import jax
import ml_collections
import orbax.checkpoint as ocp
from etils import epath

from cast_jax.tasks.base import Policy, Task, build_task
from cast_jax.train import checkpoints


@dataclass(frozen=True)
class Checkpoint:
    """A run's checkpoint, read back: its step, config, task metadata, task and parameters (host-side)."""

    step: int
    config: ml_collections.ConfigDict
    metadata: dict[str, Any]
    task: Task
    params: Any


def resolve_step(workdir: str, step: int | None) -> tuple[ocp.CheckpointManager, int]:
    manager = ocp.CheckpointManager(checkpoints.checkpoint_dir(workdir),
                                    options=ocp.CheckpointManagerOptions(read_only=True))
    steps = manager.all_steps()
    if not steps:
        raise FileNotFoundError(f"{workdir}: no complete checkpoint under {checkpoints.checkpoint_dir(workdir)}")
    if step is None:
        return manager, max(steps)
    if step not in steps:
        raise FileNotFoundError(f"{workdir}: no checkpoint for step {step}; available: {sorted(steps)}")
    return manager, step


def load_checkpoint(workdir: str | epath.PathLike, step: int | None = None) -> Checkpoint:
    """The parameters of `step` (default: the latest complete checkpoint) with the task that trained them."""
    workdir = str(workdir)
    manager, step = resolve_step(workdir, step)
    meta = checkpoints.restore_meta(manager, step)
    config = ml_collections.ConfigDict(meta["config"])
    task = build_task(config, meta["task"])
    abstract = jax.eval_shape(task.init_params, jax.random.PRNGKey(0))
    key = "ema" if config.optimizer.ema_decay > 0 and config.eval.use_ema else "params"
    device = jax.sharding.SingleDeviceSharding(jax.devices()[0])
    target = {key: jax.tree.map(lambda a: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=device), abstract)}
    restored = manager.restore(step, args=ocp.args.Composite(state=ocp.args.PyTreeRestore(
        item=target, restore_args=ocp.checkpoint_utils.construct_restore_args(target), partial_restore=True)))
    manager.close()
    return Checkpoint(step, config, meta["task"], task, restored["state"][key])


def load(workdir: str | epath.PathLike, step: int | None = None) -> Policy:
    """A policy with ``act(image: uint8 [H, W, 3], instruction: str) -> np.ndarray`` (the un-normalized chunk)."""
    checkpoint = load_checkpoint(workdir, step)
    return checkpoint.task.make_policy(checkpoint.params)


__all__ = ["Checkpoint", "load", "load_checkpoint"]
