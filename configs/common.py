"""Pieces shared by the run configs: the trainer's fields and the PaliGemma VLA's fields.

Trainer fields (every task): task, workdir, seed, num_steps, batch_size, log_interval, eval_interval,
save_interval, mesh.{data, fsdp, min_shard_bytes}, init_from, cache_dir, optimizer.*, checkpoint.*,
metrics.*, eval.*. See cast_jax/train/ for what each does.
"""

from __future__ import annotations

import ml_collections

DEFAULT_CACHE_DIR = "~/.cache/cast_jax"


def trainer_config(*, task: str, num_steps: int, batch_size: int, lr: float) -> ml_collections.ConfigDict:
    c = ml_collections.ConfigDict()
    c.task = task  # import path of the Task class (cast_jax/tasks/base.py)
    c.workdir = ""  # required; a local folder or a gs:// URL; rerunning with the same one resumes
    c.seed = 0
    c.num_steps = num_steps
    c.batch_size = batch_size  # global, over all hosts and devices
    c.log_interval = 50
    c.eval_interval = 2000  # 0 = never
    c.save_interval = 1000
    c.init_from = ""  # pretrained weights; ignored when resuming
    c.cache_dir = DEFAULT_CACHE_DIR  # generated data, trained tokenizers

    c.mesh = ml_collections.ConfigDict()
    c.mesh.data = 1
    c.mesh.fsdp = -1  # -1 = all remaining devices
    c.mesh.min_shard_bytes = 4 * 2**20  # smaller arrays are replicated

    c.optimizer = ml_collections.ConfigDict()
    c.optimizer.lr = lr
    c.optimizer.warmup_steps = min(1000, num_steps // 10)
    c.optimizer.end_lr_fraction = 0.0  # cosine ends at lr * end_lr_fraction exactly at num_steps
    c.optimizer.b1 = 0.9
    c.optimizer.b2 = 0.999
    c.optimizer.eps = 1e-8
    c.optimizer.weight_decay = 1e-4
    c.optimizer.grad_clip = 1.0  # global norm; 0 = off
    c.optimizer.grad_accum_steps = 1
    c.optimizer.freeze = ""  # regex over parameter paths, e.g. "^img/" freezes the vision tower
    c.optimizer.ema_decay = 0.0  # 0 = no EMA

    c.checkpoint = ml_collections.ConfigDict()
    c.checkpoint.keep = 3  # the last N checkpoints ...
    c.checkpoint.keep_every = 10_000  # ... plus every step divisible by this (0 = none)
    c.checkpoint.async_save = True

    c.metrics = ml_collections.ConfigDict()
    c.metrics.tensorboard = True
    c.metrics.wandb = False
    c.metrics.wandb_project = "cast_jax"
    c.metrics.peak_flops = 0.0  # per device, for MFU; 0 = look the device up

    c.eval = ml_collections.ConfigDict()
    c.eval.batch_size = batch_size
    c.eval.num_batches = 4
    c.eval.use_ema = True  # evaluate the EMA parameters when there are any
    return c


def paligemma_fields(c: ml_collections.ConfigDict, *, num_bins: int, horizon: int, action_dim: int) -> None:
    """The VLA task's fields (cast_jax/tasks/vla.py) for the pretrained PaliGemma 3B-224."""
    c.model = ml_collections.ConfigDict()
    c.model.variant = "3b-224"
    c.model.pretrained = True  # a fresh run needs init_from
    c.model.vocab_base_size = 257_152  # rows of the pretrained vocabulary; 0 = the tokenizer's piece count
    c.model.dtype = "bfloat16"
    c.model.param_dtype = "float32"
    c.model.remat_policy = "nothing_saveable"
    c.model.vision = ml_collections.ConfigDict()  # overrides of SigLIPConfig fields
    c.model.text = ml_collections.ConfigDict()  # overrides of GemmaConfig fields

    c.actions = ml_collections.ConfigDict()
    c.actions.num_bins = num_bins
    c.actions.horizon = horizon
    c.actions.dim = action_dim
    c.actions.low = -1.0
    c.actions.high = 1.0
    c.actions.order = "step_major"  # or "reverse_step_major" (cast_jax.tokenizers.action.ORDERS)
    c.actions.decoding = "argmax"  # or "median": how evaluation and the policy pick each bin (decode.RULES)
    # > 0: an action token's training target is a Gaussian of this many bins' standard deviation around its bin
    # instead of a one-hot (cast_jax.tasks.token_loss): neighbouring bins share what they learn.
    c.actions.bin_smoothing = 0.0

    c.tokenizer = ml_collections.ConfigDict()
    c.tokenizer.path = ""  # the Gemma sentencepiece model (paligemma_tokenizer.model)
    c.tokenizer.train_vocab_size = 0  # > 0: train a small one on the instructions instead (tests, demo)
    c.tokenizer.train_corpus = ""  # for that: a file of instructions, one per line ("" = the synthetic stream's)
    c.max_prefix_len = 48  # BOS + instruction + "\n"


def tiny_model(c: ml_collections.ConfigDict, image_size: int = 28) -> None:
    """A random-init PaliGemma of a few thousand parameters (seconds per run on a CPU)."""
    c.model.pretrained = False
    c.model.vocab_base_size = 0
    c.model.dtype = "float32"
    c.model.remat_policy = "none"
    c.model.vision = ml_collections.ConfigDict(
        {"image_size": image_size, "patch_size": 14, "width": 32, "depth": 1, "mlp_dim": 64, "num_heads": 2})
    c.model.text = ml_collections.ConfigDict(
        {"width": 32, "depth": 1, "mlp_dim": 64, "num_heads": 2, "num_kv_heads": 1, "head_dim": 16})
    c.tokenizer.train_vocab_size = 300
    c.max_prefix_len = 12


def data_fields(c: ml_collections.ConfigDict, *, datasets: str, branch_weights: dict[str, float],
                metres_per_unit: float, standardize: str = "cast") -> None:
    """The input pipeline's fields (cast_jax/data via cast_jax/tasks/pipeline_stream.py)."""
    c.data = ml_collections.ConfigDict()
    c.data.source = "rlds"  # "rlds" (cast_jax/data) or "synthetic" (cast_jax/tasks/synthetic.py)
    c.data.data_dir = ""  # TFDS folder holding the built datasets (local or gs://)
    c.data.datasets = datasets  # comma-separated RLDS dataset names under data_dir
    # The datasets' layout (cast_jax.data.rlds.STANDARDIZERS): "cast" (CAST schema, navigation poses),
    # "cast_manip" (CAST schema with 7-D actions), "bridge" (Open X-Embodiment Bridge, originals only), "navbench".
    c.data.standardize = standardize
    c.data.branch_weights = ml_collections.ConfigDict(branch_weights)  # one source per branch with weight > 0
    c.data.train_split = "train"
    c.data.eval_split = "val"
    c.data.normalization = "bounds"  # "none" | "normal" | "bounds" (cast_jax.data.config.Normalization)
    # Navigation chunks past an episode's last pose: "mask" (no target) | "hold" (stand still, trained like real
    # steps; cast_jax.data.config.TrajectoryConfig.chunk_end).
    c.data.chunk_end = "mask"
    # Counterfactual frames before the branch frame b that also train on the counterfactual instruction
    # (cast_jax.data.config.TrajectoryConfig.counterfactual_label_frames): None = the whole prefix (the paper's
    # choice); a single-frame policy learns from a prefix frame whose chunk is all executed motion only that the
    # instruction does not matter, since the same frame carries every branch's instruction with that one motion.
    c.data.counterfactual_label_frames = ml_collections.config_dict.placeholder(int)
    c.data.augment = True
    c.data.shuffle_buffer = 50_000
    c.data.num_threads = 8
    c.data.metres_per_unit = metres_per_unit  # raw action unit in metres, for the metric errors
