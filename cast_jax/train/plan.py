"""The dry run: a config's sharding plan and per-device memory on N devices, from shapes alone.

Nothing is allocated and no device is needed: shapes come from `jax.eval_shape`, layouts from the sharding
rule of mesh.py. Activation memory is not included (it depends on the remat policy and on XLA's schedule);
compile on the target hardware for that figure.
"""

from __future__ import annotations

import jax
import ml_collections
import numpy as np

from cast_jax.tasks.base import build_task
from cast_jax.train import mesh as mesh_lib
from cast_jax.train import optimizer as optimizer_lib
from cast_jax.train import state as state_lib
from cast_jax.train.loop import check_batch_sizes

MiB = 2**20
LARGEST = 5  # arrays listed by size at the end of the plan


def _leaves_with_paths(tree):
    return [(optimizer_lib.path_str(p), x) for p, x in jax.tree_util.tree_flatten_with_path(tree)[0]]


def describe(config: ml_collections.ConfigDict, num_devices: int | None = None) -> str:
    """A printable plan: the mesh, every parameter's layout, and the per-device memory of the train state."""
    n = num_devices or jax.device_count()
    data, fsdp = mesh_lib.mesh_shape(config.mesh, n)
    sizes = {"data": data, "fsdp": fsdp}
    check_batch_sizes(config, n, 1)
    task = build_task(config, None)
    abstract_params = jax.eval_shape(task.init_params, jax.random.PRNGKey(0))
    tx = optimizer_lib.make_optimizer(config.optimizer, config.num_steps, abstract_params)
    use_ema = config.optimizer.ema_decay > 0
    abstract = state_lib.abstract_state(task.init_params, tx, use_ema)
    frozen = dict(_leaves_with_paths(optimizer_lib.frozen_mask(abstract_params, config.optimizer.freeze)))
    min_bytes = config.mesh.min_shard_bytes

    def layout(x) -> tuple[jax.sharding.PartitionSpec, int, int]:
        itemsize = np.dtype(x.dtype).itemsize
        spec = mesh_lib.shard_spec(x.shape, itemsize, fsdp, min_bytes)
        total = int(np.prod(x.shape, dtype=np.int64)) * itemsize
        return spec, total, mesh_lib.bytes_per_device(x.shape, itemsize, spec, sizes)

    lines = [f"config task {config.task}; {n} devices, mesh data={data} x fsdp={fsdp}",
             f"global batch {config.batch_size} = {config.batch_size // n} per device, "
             f"{config.optimizer.grad_accum_steps} accumulation step(s)", "",
             f"{'parameter':<72} {'shape':<24} {'dtype':<9} {'spec':<26} {'MiB/device':>10}"]
    n_params = n_trained = 0
    param_device = grad_device = 0
    leaves = _leaves_with_paths(abstract.params)
    for path, x in leaves:
        spec, total, per_device = layout(x)
        count = int(np.prod(x.shape, dtype=np.int64))
        n_params += count
        param_device += per_device
        if not frozen[path]:
            n_trained += count
            grad_device += per_device
        tag = " (frozen)" if frozen[path] else ""
        lines.append(f"{path + tag:<72} {tuple(x.shape)!s:<24} {x.dtype!s:<9} {tuple(spec)!s:<26} "
                     f"{per_device / MiB:>10.1f}")
    opt_device = sum(layout(x)[2] for x in jax.tree.leaves(abstract.opt_state))
    ema_device = sum(layout(x)[2] for x in jax.tree.leaves(abstract.ema)) if use_ema else 0
    total = param_device + opt_device + ema_device + grad_device
    lines += ["",
              f"parameters: {n_params:,} ({n_trained:,} trained)",
              "per-device memory (MiB):",
              f"  parameters        {param_device / MiB:>10.1f}",
              f"  optimizer state   {opt_device / MiB:>10.1f}",
              f"  EMA               {ema_device / MiB:>10.1f}",
              f"  gradients         {grad_device / MiB:>10.1f}   (transient, in the step)",
              f"  total             {total / MiB:>10.1f}   = {total / 2**30:.2f} GiB, activations not included",
              f"  unsharded total   {_replicated_total(abstract, frozen) / MiB:>10.1f}"
              "   (what one device would hold without FSDP)"]
    # The few arrays that decide whether the state fits: how each is split, and what one device keeps of it.
    lines += ["", f"largest arrays ({LARGEST} of {len(leaves)}):"]
    for path, x in sorted(leaves, key=lambda px: -int(np.prod(px[1].shape, dtype=np.int64)))[:LARGEST]:
        spec, total_bytes, per_device = layout(x)
        lines.append(f"  {path:<64} {tuple(x.shape)!s:<22} {tuple(spec)!s:<24} "
                     f"{total_bytes / MiB:>9.1f} MiB -> {per_device / MiB:>8.1f} MiB/device")
    return "\n".join(lines)


def _replicated_total(abstract: state_lib.TrainState, frozen: dict[str, bool]) -> int:
    size = lambda x: int(np.prod(x.shape, dtype=np.int64)) * np.dtype(x.dtype).itemsize
    grads = sum(size(x) for p, x in _leaves_with_paths(abstract.params) if not frozen[p])
    return sum(size(x) for x in jax.tree.leaves(abstract)) + grads
