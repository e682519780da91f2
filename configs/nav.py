"""Navigation VLA (the paper's): PaliGemma 3B-224 + 128 action bins, chunks of 8 (dx, dy), CAST mixture.

Variants (``--config=nav:VARIANT``):
  (none)    the paper's run: init_from a PaliGemma checkpoint, batch 384, lr 1e-4, 40k steps, v4-16 mesh,
            hindsight + counterfactual + atomic branches.
  standard  the paper's "Standard VLA" baseline: hindsight labels only.
  tiny      a tiny random-init model on a small generated stream: seconds per run (tests).
  demo      the end-to-end demo (python -m cast_jax.demo): a small model on the synthetic world.
  sim       the synthetic world's CPU recipe (the steerability experiment's arms): a PaliGemma-architecture
            model of about 1.5M parameters at 64 px, 8 px patches, on 300 explored trajectories. Its data is
            where `python -m cast_jax.demo --config=nav:sim` caches it (which also trains and evaluates).
"""

from __future__ import annotations

import ml_collections

from configs import common

# Sampling weights of the CAST branches (hindsight / counterfactual / atomic) in the full mixture.
CAST_MIXTURE = {"hindsight": 1.0, "counterfactual": 1.0, "atomic": 0.25}


def get_config(variant: str | None = None) -> ml_collections.ConfigDict:
    c = common.trainer_config(task="cast_jax.tasks.vla.VLATask", num_steps=40_000, batch_size=384, lr=1e-4)
    common.paligemma_fields(c, num_bins=128, horizon=8, action_dim=2)
    # A TPU v4-16 has 8 chips (one JAX device each, 2 hosts): FSDP over all 8; -1 turns more devices into
    # data parallelism (16 devices -> data 2 x fsdp 8).
    c.mesh.data = -1
    c.mesh.fsdp = 8

    # Navigation targets are per-step deltas in waypoint-spacing units (about 0.25 m for GNM data).
    common.data_fields(c, datasets="gnm", branch_weights=CAST_MIXTURE, metres_per_unit=0.25)

    if variant in (None, ""):
        return c
    if variant == "standard":
        c.data.branch_weights = ml_collections.ConfigDict({"hindsight": 1.0, "counterfactual": 0.0, "atomic": 0.0})
        return c
    if variant == "tiny":
        common.tiny_model(c)
        c.actions.num_bins = 32
        c.data.source = "synthetic"
        c.num_steps = 60
        c.batch_size = 16
        c.eval.batch_size = 8
        c.eval.num_batches = 1
        c.log_interval = 10
        c.eval_interval = 0
        c.save_interval = 20
        c.mesh.data, c.mesh.fsdp = 1, -1
        c.mesh.min_shard_bytes = 0  # shard everything that divides, so the tiny model exercises the rule
        c.optimizer.lr = 3e-3
        c.optimizer.warmup_steps = 5
        c.optimizer.weight_decay = 0.0
        c.metrics.tensorboard = False
        return c
    if variant == "demo":
        common.tiny_model(c, image_size=56)
        c.model.vision.width = 64
        c.model.text.update(width=64, depth=2, mlp_dim=128, num_heads=4, num_kv_heads=1, head_dim=16)
        # python -m cast_jax.demo explores, trains the atomic policy and augments on first use; the paths
        # below are where it caches that data for the default demo fields (cast_jax.demo.data_root).
        c.demo = ml_collections.ConfigDict({"num_trajectories": 60, "image_size": 64, "atomic_steps": 800,
                                            "augment": "demo"})  # augment: the configs/augment.py variant
        demo_root = f"{common.DEFAULT_CACHE_DIR}/demo/v7_n60_s0_px64_a800_demo"
        c.data.data_dir = f"{demo_root}/augmented/tfds"
        c.data.datasets = "sim_cast"
        c.data.branch_weights = ml_collections.ConfigDict({"hindsight": 1.0, "counterfactual": 1.0})
        c.data.metres_per_unit = 0.2
        c.data.augment = False
        c.data.shuffle_buffer = 5000
        c.data.num_threads = 2
        c.tokenizer.train_corpus = f"{demo_root}/instructions.txt"
        c.tokenizer.train_vocab_size = 400
        c.max_prefix_len = 20
        c.num_steps = 1500
        c.batch_size = 32
        c.eval.batch_size = 32
        c.eval.num_batches = 2
        c.log_interval = 100
        c.eval_interval = 500
        c.save_interval = 500
        c.mesh.data, c.mesh.fsdp = 1, -1
        c.optimizer.lr = 1e-3
        c.optimizer.warmup_steps = 50
        c.metrics.tensorboard = False
        return c
    if variant == "sim":
        c = get_config("demo")
        c.demo.num_trajectories, c.demo.augment = 300, "sim"
        sim_root = f"{common.DEFAULT_CACHE_DIR}/demo/v7_n300_s0_px64_a800_sim"
        c.data.data_dir = f"{sim_root}/augmented/tfds"
        c.tokenizer.train_corpus = f"{sim_root}/instructions.txt"
        c.data.branch_weights = ml_collections.ConfigDict(CAST_MIXTURE)
        # 64 image tokens: a coloured object a few metres away covers a patch or two.
        c.model.vision.update(image_size=64, patch_size=8, width=128, depth=3, mlp_dim=256, num_heads=4)
        c.model.text.update(width=128, depth=3, mlp_dim=256, num_heads=4, num_kv_heads=1, head_dim=32)
        # The chunk's far end first: where it goes is decided before the steps that lead there.
        c.actions.order = "reverse_step_major"
        # A turn's far end spreads over many bins, a stop's sits in one: argmax picks the stop (decode.RULES).
        c.actions.decoding = "median"
        # A counterfactual trains on its branch frame and the frame before it (whose chunk is the branch's motion
        # from its second step on), not on the prefix: on v7 data this raised the validation steerability probe
        # from 0.21 to 0.32 (counterfactual branch 0.14 -> 0.35) at 4000 steps; closed loop the same within noise
        # (11/81 vs 10/81 on benchmark seed 1, 3 starts per task).
        c.data.counterfactual_label_frames = 1
        # More steps do not help: on a 6000-step schedule 10/81 at 4000, 7/81 at 5000, 6/81 at 6000 (validation loss
        # flat at 1.90 from 5000).
        # The model does not bind a colour word to the image on this recipe's labels: trained on
        # cast_jax.sim.grounding_data alone (each frame labelled once per name of the coloured pair in view, with the
        # atomic command's canonical motion) it heads for one of the pair, not the named one (grounding probe 40-64%),
        # and two coloured squares on grey stay at 50% too. The same model learns it on the squares within 600 steps
        # when the target is where the square is (its column) instead of one of five commands: README, steerability.
        c.num_steps = 4000
        c.eval_interval = 1000
        c.save_interval = 1000
        c.optimizer.warmup_steps = 100
        return c
    raise ValueError(f"configs/nav.py: unknown variant {variant!r}; expected one of: standard, tiny, demo, sim")
