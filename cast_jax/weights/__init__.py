"""PaliGemma weights: big_vision .npz and Hugging Face directories in and out, checked strictly.

    checkpoint = open_checkpoint("paligemma-3b-pt-224.npz", num_action_tokens=128)
    params = checkpoint.params()             # numpy tree for PaliGemma(checkpoint.config).apply
    save_hf(params, checkpoint.config, "out/", tokenizer="tokenizer.model", action_tokenizer=bins)
"""

from cast_jax.weights.checkpoint import Checkpoint, detect_format, load_params, open_checkpoint, save_hf, save_npz
from cast_jax.weights.errors import CheckpointError

__all__ = ["Checkpoint", "CheckpointError", "detect_format", "load_params", "open_checkpoint", "save_hf", "save_npz"]
