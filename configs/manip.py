"""Manipulation VLA (the paper's Bridge run): PaliGemma 3B-224 + 512 action bins, batch 512, 60k steps.

The manipulation atomic policy outputs non-chunked Cartesian deltas, so the chunk is one step of the 7-d
Bridge action (xyz, rpy deltas and the gripper), normalized by dataset bounds (the gripper left raw).

Variants (``--config=manip:VARIANT``):
  (none)    CAST-schema episodes with 7-d actions (standardizer "cast_manip"): hindsight + counterfactual.
  bridge    Bridge-layout RLDS (Open X-Embodiment `bridge_dataset`, the tabletop world's demonstrations):
            original episodes only, their task instructions as labels (the "Standard VLA" data).
"""

from __future__ import annotations

import ml_collections

from configs import common


def get_config(variant: str | None = None) -> ml_collections.ConfigDict:
    c = common.trainer_config(task="cast_jax.tasks.vla.VLATask", num_steps=60_000, batch_size=512, lr=1e-4)
    common.paligemma_fields(c, num_bins=512, horizon=1, action_dim=7)
    c.mesh.data = -1
    c.mesh.fsdp = 8  # the paper trained on 8 x H200

    common.data_fields(c, datasets="bridge", branch_weights={"hindsight": 1.0, "counterfactual": 1.0, "atomic": 0.0},
                       metres_per_unit=1.0, standardize="cast_manip")  # Bridge actions are already metric deltas
    if variant in (None, ""):
        return c
    if variant == "bridge":
        c.data.datasets = "bridge_dataset"
        c.data.standardize = "bridge"
        c.data.branch_weights = ml_collections.ConfigDict({"hindsight": 1.0, "counterfactual": 0.0, "atomic": 0.0})
        return c
    raise ValueError(f"configs/manip.py: unknown variant {variant!r}; expected 'bridge' or none")
