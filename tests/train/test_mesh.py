"""The mesh and the sharding rule."""

from __future__ import annotations

import ml_collections
import pytest
from jax.sharding import PartitionSpec as P

from cast_jax.errors import ConfigError
from cast_jax.train.mesh import bytes_per_device, mesh_shape, shard_spec


def _mesh(data, fsdp):
    return ml_collections.ConfigDict({"data": data, "fsdp": fsdp})


@pytest.mark.parametrize("data, fsdp, n, expected", [(1, -1, 8, (1, 8)), (2, -1, 8, (2, 4)), (-1, 4, 8, (2, 4)),
                                                     (2, 4, 8, (2, 4)), (1, 1, 1, (1, 1))])
def test_mesh_shape(data, fsdp, n, expected):
    assert mesh_shape(_mesh(data, fsdp), n) == expected


@pytest.mark.parametrize("data, fsdp, n", [(3, -1, 8), (2, 2, 8), (-1, -1, 8), (-1, 3, 8), (0, 1, 1)])
def test_mesh_that_does_not_divide_the_devices(data, fsdp, n):
    with pytest.raises(ConfigError, match=rf"mesh.data={data} x mesh.fsdp={fsdp}|both be -1"):
        mesh_shape(_mesh(data, fsdp), n)


def test_rule_shards_the_largest_divisible_axis():
    # [L=18, N=8, D=2048, H=256] on fsdp 16: D is the largest axis that 16 divides.
    assert shard_spec((18, 8, 2048, 256), 4, 16) == P(None, None, "fsdp", None)
    # The largest axis (257153) is not divisible: the next largest one is taken.
    assert shard_spec((257_153, 2048), 4, 16) == P(None, "fsdp")
    # Ties go to the earlier axis.
    assert shard_spec((1024, 1024), 4, 8) == P("fsdp", None)


def test_rule_replicates_small_and_indivisible_arrays():
    assert shard_spec((2048,), 4, 16) == P()  # 8 KiB < 4 MiB
    assert shard_spec((3, 5, 7_000_001), 4, 16) == P()  # nothing divisible by 16
    assert shard_spec((4096, 4096), 4, 1) == P()  # fsdp of 1
    assert shard_spec((64, 64), 4, 4, min_shard_bytes=0) == P("fsdp", None)


def test_bytes_per_device():
    sizes = {"data": 2, "fsdp": 8}
    assert bytes_per_device((1024, 1024), 4, P(None, "fsdp"), sizes) == 4 * 2**20 // 8
    assert bytes_per_device((1024, 1024), 4, P(("data", "fsdp"), None), sizes) == 4 * 2**20 // 16
    assert bytes_per_device((1024,), 4, P(), sizes) == 4096
