"""Manipulation VLA (the paper's Bridge run): PaliGemma 3B-224 + 512 action bins, batch 512, 60k steps.

The manipulation atomic policy outputs non-chunked Cartesian deltas, so the chunk is one step of the 7-d
Bridge action (xyz, rpy deltas and the gripper), normalized by dataset bounds (the gripper left raw).

Variants (``--config=manip:VARIANT``):
  (none)    CAST-schema episodes with 7-d actions (standardizer "cast_manip"): hindsight + counterfactual.
  bridge    Bridge-layout RLDS (Open X-Embodiment `bridge_dataset`, the tabletop world's demonstrations):
            original episodes only, their task instructions as labels (the "Standard VLA" data).
  tabletop  the tabletop world's CPU recipe, CAST arm: a PaliGemma-architecture model of about 1M parameters
            from scratch at 64 px (8 px patches) with a sentencepiece tokenizer trained on the instructions
            (tokenizer.train_corpus), reading an `augment:manip` output (data.data_dir, datasets
            cast_augmented): the original episodes with their tasks + the counterfactual branches.
  tabletop_standard  the same model, steps, batch and seed on the Bridge-layout tabletop demonstrations
            (data.data_dir = <demos>/tfds, datasets tabletop): task instructions only, the Standard VLA.
The two tabletop variants differ only in their data fields; `python -m cast_jax.experiments.manipulation`
trains both and compares them closed loop.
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
    if variant in ("tabletop", "tabletop_standard"):
        tabletop(c)
        if variant == "tabletop_standard":
            c.data.datasets = "tabletop"
            c.data.standardize = "bridge"
            c.data.branch_weights = ml_collections.ConfigDict({"hindsight": 1.0, "counterfactual": 0.0,
                                                               "atomic": 0.0})
        return c
    raise ValueError(f"configs/manip.py: unknown variant {variant!r}; expected one of: bridge, tabletop, "
                     "tabletop_standard (or none)")


def tabletop(c: ml_collections.ConfigDict) -> None:
    """The small from-scratch model and CPU trainer fields both tabletop arms share (the CAST arm's data)."""
    common.tiny_model(c, image_size=64)
    c.model.vision.update(image_size=64, patch_size=8, width=128, depth=3, mlp_dim=256, num_heads=4)
    c.model.text.update(width=128, depth=3, mlp_dim=256, num_heads=4, num_kv_heads=1, head_dim=32)
    c.tokenizer.train_vocab_size = 300
    c.tokenizer.train_corpus = ""  # required: a file of the instructions both arms see, one per line
    c.max_prefix_len = 24  # BOS + "put the yellow basket ..." + "\n" fits with room to spare
    c.data.datasets = "cast_augmented"  # configs/augment.py's default output name
    # A counterfactual episode's prefix frames carry the executed actions; with one-step chunks only the branch
    # frame holds the counterfactual action, so only it trains on the counterfactual task.
    c.data.counterfactual_label_frames = 0
    c.data.augment = False
    c.data.shuffle_buffer = 5000
    c.data.num_threads = 2
    c.num_steps = 500  # about 7 minutes on two busy CPU cores (1.3 steps/s)
    c.batch_size = 32
    c.eval.batch_size = 32
    c.eval.num_batches = 2
    c.log_interval = 50
    c.eval_interval = 250
    c.save_interval = 250
    c.mesh.data, c.mesh.fsdp = 1, -1
    c.optimizer.lr = 1e-3
    c.optimizer.warmup_steps = 100
    c.checkpoint.keep_every = 0
    c.metrics.tensorboard = False
