"""Diffusion atomic policy pi_a(a_{t:t+H} | atomic command, o_t) (the paper's NoMaD-style model).

Variants (``--config=atomic:VARIANT``):
  (none)  the paper's size: EfficientNet-B0 per frame (2 context frames + the current one, 96 x 96),
          4-layer fusion transformer (d = 128), 1-D UNet 64/128/256, DDPM with 15 squared-cosine steps,
          AdamW 1e-4, EMA 0.999 used for sampling. Trains on the synthetic worlds out of the box; real
          data: --config.data.source=rlds --config.data.data_dir=DIR --config.data.name=gnm/img96.
  tiny    a small model on 32 px synthetic frames: a few minutes on a CPU (command-following check).
  demo    tiny, trained for fewer steps: the atomic policy of python -m cast_jax.demo.
  manip   the manipulation atomic policy (cast_jax.tasks.manip_atomic): one 7-D Bridge action per step,
          conditioned on a subtask or move command (text encoder), MLP denoiser; trains on tabletop
          demonstrations out of the box (data.source=tabletop), or a CAST-schema dataset with per-step
          actions and atomic episodes (--config.data.source=rlds).
  manip_tiny  manip at test size: 64 px frames, a small model, 48 demonstrations.
"""

from __future__ import annotations

import ml_collections

from configs import common


def model_fields(**overrides) -> ml_collections.ConfigDict:
    """cast_jax.models.atomic.AtomicModelConfig fields (the defaults are the paper's size)."""
    m = ml_collections.ConfigDict()
    m.encoder = "b0"  # b0 | b1 | b2 | b3
    m.encoder_width = None  # overrides of the size's width / depth multipliers
    m.encoder_depth = None
    m.encoder_head_channels = 1280
    m.input_size = (96, 96)  # the frames the policy takes (what the data is decoded to)
    m.image_size = (96, 96)  # what the encoder sees, after the crop and a resize
    m.crop_aspect = None  # width / height of a center crop (e.g. 4 / 3), None = none
    m.context = 3  # frames per observation, the current one included
    m.horizon = 8
    m.action_dim = 2
    m.embed_dim = 128
    m.fusion_layers = 4
    m.fusion_heads = 4
    m.command_encoder = "embedding"  # embedding (the six atomic commands) | text (free-form commands)
    m.max_command_bytes = 64
    m.text_layers = 2
    m.use_command = True  # False: the command-blind control
    m.denoiser = "unet"  # unet | mlp
    m.unet_dims = (64, 128, 256)
    m.unet_kernel = 5
    m.norm_groups = 8
    m.mlp_width = 512
    m.mlp_blocks = 3
    m.time_embed_dim = 64
    m.diffusion_steps = 15
    m.update(overrides)
    return m


def cpu_run(c: ml_collections.ConfigDict, *, num_steps: int, eval_batch_size: int) -> None:
    """The trainer fields of a small run on a few CPU cores (the tiny and manip_tiny variants)."""
    c.data.shuffle_buffer = 5000
    c.data.num_threads = 2
    c.num_steps = num_steps
    c.batch_size = 64
    c.eval.batch_size = eval_batch_size
    c.eval.num_batches = 2
    c.log_interval = 50
    c.eval_interval = 500
    c.save_interval = 500
    c.optimizer.lr = 1e-3
    c.optimizer.warmup_steps = 50
    c.optimizer.ema_decay = 0.99
    c.checkpoint.keep_every = 0
    c.metrics.tensorboard = False


def get_config(variant: str | None = None) -> ml_collections.ConfigDict:
    c = common.trainer_config(task="cast_jax.tasks.atomic.AtomicTask", num_steps=100_000, batch_size=256, lr=1e-4)
    c.optimizer.ema_decay = 0.999
    c.optimizer.weight_decay = 1e-4
    c.eval_interval = 5000
    c.eval.batch_size = 240  # a multiple of the six commands: balanced evaluation batches
    c.model = model_fields()

    c.data = ml_collections.ConfigDict()
    c.data.source = "sim"  # sim (synthetic worlds, built into cache_dir on first use) | rlds
    c.data.data_dir = ""  # rlds: the TFDS folder
    c.data.name = ""  # rlds: the dataset (original, hindsight-branch episodes of the CAST schema)
    c.data.train_split = "train"
    c.data.eval_split = "val"  # "" = no evaluation
    c.data.waypoint_spacing = 0.0  # > 0 overrides the episodes' metres per step
    c.data.augment = False  # random resized crop + colour jitter of training frames (cast_jax.data.frames)
    c.data.history_dropout = 0.0  # probability of masking each context frame (never the current one)
    c.data.shuffle_buffer = 20_000  # frames, held encoded
    c.data.episode_buffer = 16  # episodes interleaved into the frame stream
    c.data.num_threads = 4
    c.data.sim = ml_collections.ConfigDict()
    c.data.sim.num_trajectories = 300
    c.data.sim.val_trajectories = 30
    c.data.sim.seed = 0
    c.data.sim.image_size = 96

    c.sampling = ml_collections.ConfigDict()
    c.sampling.method = "ddpm"  # ddpm: every training step | ddim: ddim_steps deterministic steps (eta)
    c.sampling.ddim_steps = 5
    c.sampling.eta = 0.0

    if variant in (None, ""):
        return c
    if variant == "tiny":
        c.model = model_fields(
            encoder_width=0.25, encoder_depth=0.34, encoder_head_channels=128, input_size=(32, 32),
            image_size=(32, 32), context=2, embed_dim=64, fusion_layers=2, fusion_heads=4, unet_dims=(32, 64),
            mlp_width=128, mlp_blocks=2, time_embed_dim=32)
        c.data.sim.num_trajectories = 120
        c.data.sim.val_trajectories = 30
        c.data.sim.image_size = 32
        cpu_run(c, num_steps=1500, eval_batch_size=120)
        return c
    if variant == "demo":  # what python -m cast_jax.demo trains to draw its counterfactual actions
        c = get_config("tiny")
        c.num_steps = 800
        c.eval.num_batches = 1
        c.log_interval = 100
        c.eval_interval = 400
        c.save_interval = 400
        return c
    if variant in ("manip", "manip_tiny"):
        c.task = "cast_jax.tasks.manip_atomic.ManipAtomicTask"
        c.model = model_fields(input_size=(128, 128), image_size=(96, 96), context=2, horizon=1, action_dim=7,
                               command_encoder="text", denoiser="mlp")
        c.eval.batch_size = 256
        c.data.source = "tabletop"  # tabletop (scripted demonstrations, built into cache_dir) | rlds
        c.data.levels = "subtask,move"  # which per-step labels are commands (cast_jax.data.subtasks.LABEL_FIELDS)
        c.data.tabletop = ml_collections.ConfigDict()
        c.data.tabletop.episodes = 400
        c.data.tabletop.val_episodes = 40
        c.data.tabletop.seed = 0
        c.data.tabletop.image_size = 128
        if variant == "manip":
            return c
        c.model = model_fields(
            encoder_width=0.25, encoder_depth=0.34, encoder_head_channels=128, input_size=(64, 64),
            image_size=(64, 64), context=2, horizon=1, action_dim=7, embed_dim=64, fusion_layers=2, fusion_heads=4,
            command_encoder="text", text_layers=1, denoiser="mlp", mlp_width=128, mlp_blocks=2, time_embed_dim=32)
        c.data.tabletop.episodes, c.data.tabletop.val_episodes, c.data.tabletop.image_size = 48, 8, 64
        cpu_run(c, num_steps=1000, eval_batch_size=128)
        return c
    raise ValueError(f"configs/atomic.py: unknown variant {variant!r}; expected: tiny, demo, manip, manip_tiny "
                     "(or none)")
