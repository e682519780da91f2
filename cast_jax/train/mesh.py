"""The (data, fsdp) device mesh and the one rule that shards parameters and optimizer state over it.

Sharding rule (FSDP / ZeRO-3 style): an array of at least `min_shard_bytes` is split along its largest
axis whose size the fsdp axis divides (ties go to the earlier axis); smaller arrays, and arrays with no
such axis, are replicated. Optimizer moments have the parameters' shapes and so get the same layout.
Batches are split along their leading axis over both mesh axes, i.e. over every device.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import jax
import ml_collections
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from cast_jax.errors import ConfigError

AXES = ("data", "fsdp")
BATCH_AXES = AXES  # the leading batch axis is split over both mesh axes
DEFAULT_MIN_SHARD_BYTES = 4 * 2**20


def mesh_shape(mesh_config: ml_collections.ConfigDict, num_devices: int) -> tuple[int, int]:
    """(data, fsdp) sizes; one of them may be -1 (= all remaining devices)."""
    data, fsdp = int(mesh_config.data), int(mesh_config.fsdp)
    if data == -1 and fsdp == -1:
        raise ConfigError("mesh.data and mesh.fsdp cannot both be -1")
    if data == -1:
        data = num_devices // fsdp if fsdp > 0 and num_devices % fsdp == 0 else 0
    if fsdp == -1:
        fsdp = num_devices // data if data > 0 and num_devices % data == 0 else 0
    if data <= 0 or fsdp <= 0 or data * fsdp != num_devices:
        raise ConfigError(
            f"mesh.data={mesh_config.data} x mesh.fsdp={mesh_config.fsdp} does not fit the {num_devices} devices "
            "(their product must equal the device count; -1 takes the remaining devices)"
        )
    return data, fsdp


def make_mesh(mesh_config: ml_collections.ConfigDict, devices: Sequence[jax.Device] | None = None) -> Mesh:
    """A ("data", "fsdp") mesh over all (global) devices, fsdp being the fastest-varying axis."""
    devices = list(jax.devices() if devices is None else devices)
    shape = mesh_shape(mesh_config, len(devices))
    try:
        from jax.experimental import mesh_utils

        grid = mesh_utils.create_device_mesh(shape, devices)  # topology-aware on TPU
    except (ValueError, NotImplementedError, AssertionError):
        grid = np.asarray(devices).reshape(shape)
    return Mesh(grid, AXES)


def shard_spec(shape: Sequence[int], itemsize: int, fsdp_size: int,
               min_shard_bytes: int = DEFAULT_MIN_SHARD_BYTES) -> PartitionSpec:
    """The rule above, for one array of `shape` with `itemsize`-byte elements."""
    nbytes = int(np.prod(shape, dtype=np.int64)) * itemsize
    if fsdp_size == 1 or nbytes < min_shard_bytes:
        return PartitionSpec()
    candidates = [(size, -i) for i, size in enumerate(shape) if size % fsdp_size == 0 and size >= fsdp_size]
    if not candidates:
        return PartitionSpec()
    _, neg_axis = max(candidates)
    spec = [None] * len(shape)
    spec[-neg_axis] = "fsdp"
    return PartitionSpec(*spec)


def tree_shardings(tree: Any, mesh: Mesh, min_shard_bytes: int = DEFAULT_MIN_SHARD_BYTES) -> Any:
    """NamedShardings by the rule for every array-like leaf (anything with shape and dtype) of `tree`."""
    fsdp = mesh.shape["fsdp"]

    def one(x):
        spec = shard_spec(x.shape, np.dtype(x.dtype).itemsize, fsdp, min_shard_bytes)
        return NamedSharding(mesh, spec)

    return jax.tree.map(one, tree)


def batch_sharding(mesh: Mesh) -> NamedSharding:
    """Leading axis over every device."""
    return NamedSharding(mesh, PartitionSpec(BATCH_AXES))


def replicated(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, PartitionSpec())


def bytes_per_device(shape: Sequence[int], itemsize: int, spec: PartitionSpec, mesh_sizes: dict[str, int]) -> int:
    """Bytes one device holds of an array laid out by `spec` (for the dry-run plan)."""
    total = int(np.prod(shape, dtype=np.int64)) * itemsize
    split = 1
    for axes in spec:
        for axis in (axes,) if isinstance(axes, str) else (axes or ()):
            split *= mesh_sizes[axis]
    return total // split
