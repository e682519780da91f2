"""The model-ready VLA batch: one preprocessing function shared by training and serving.

`make_model_inputs` is the one constructor of `VLABatch` (a pytree of numpy arrays, leading batch axis B):

    image         uint8 [B, h, w, 3]        (window T > 1: [B, T, h, w, 3] plus image_mask bool [B, T])
                  raw pixels; the model scales to [-1, 1] on device (4x less host->device traffic).
    tokens        int32 [B, L]               L = max_prefix_len + max_suffix_len
    input_mask    bool  [B, L]               real (non-padding) tokens
    mask_ar       bool  [B, L]               suffix tokens (causal); prefix is bidirectional with the image
    loss_mask     bool  [B, L]               suffix tokens that carry a target: the action tokens of real
                                             chunk steps, and EOS
    actions       float32 [B, H, D]          normalized targets (training only)
    action_mask   bool  [B, H]               False on padded chunk steps (training only)
    dataset_id    int32 [B], branch_id int32 [B]   when given: index into DataPipeline.dataset_names and
                                             cast_jax.data.schema.Branch (hindsight 0, counterfactual 1, atomic 2)
    episode_id    object [B], frame_index int32 [B]   host-side only, when the pipeline is asked for metadata

Absent fields are None (no leaves), so a serving batch and a training batch are the same type.

Text layout (cast_jax.tokenizers.prompt): [BOS] prompt ["\\n"] | action tokens [EOS] | padding. At serving
time (actions=None) only the prefix is laid out: L = max_prefix_len and no loss mask is meaningful.
"""

from __future__ import annotations

import base64
import dataclasses
import hashlib
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from cast_jax.tokenizers import vocab
from cast_jax.tokenizers.action import BinActionTokenizer
from cast_jax.tokenizers.prompt import build_text_batch
from cast_jax.tokenizers.text import TextTokenizer


@dataclasses.dataclass(frozen=True)
class TokenizerSpec:
    """Everything that fixes the token layout; stored in checkpoints (`to_metadata`) so serving matches training.

    Attributes:
      spm_model: the sentencepiece model: a file, or its serialized bytes.
      action: the action-bin tokenizer (bins, horizon, dim, first id).
      max_prefix_len: room for BOS + prompt + newline (longer prompts are truncated).
      prompt_template: how an instruction becomes the prompt text ("{instruction}" is replaced).
    """

    spm_model: str | bytes
    action: BinActionTokenizer
    max_prefix_len: int = 32
    prompt_template: str = "{instruction}"

    @property
    def max_suffix_len(self) -> int:
        return self.action.num_tokens + 1  # + EOS

    def model_bytes(self) -> bytes:
        return self.spm_model if isinstance(self.spm_model, bytes) else Path(self.spm_model).read_bytes()

    def to_metadata(self) -> dict[str, Any]:
        """JSON with the sentencepiece model embedded (a checkpoint must not depend on a file elsewhere)."""
        model = self.model_bytes()
        return {"model_b64": base64.b64encode(model).decode(), "sha256": hashlib.sha256(model).hexdigest(),
                "action": self.action.to_dict(), "max_prefix_len": self.max_prefix_len,
                "prompt_template": self.prompt_template}

    @classmethod
    def from_metadata(cls, d: Mapping[str, Any]) -> TokenizerSpec:
        return cls(spm_model=base64.b64decode(d["model_b64"]), action=BinActionTokenizer.from_dict(d["action"]),
                   max_prefix_len=int(d["max_prefix_len"]), prompt_template=d["prompt_template"])


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class VLABatch:
    """The model-ready VLA batch (module docstring); built by `make_model_inputs` only."""

    image: np.ndarray
    tokens: np.ndarray
    input_mask: np.ndarray
    mask_ar: np.ndarray
    loss_mask: np.ndarray
    image_mask: np.ndarray | None = None
    actions: np.ndarray | None = None
    action_mask: np.ndarray | None = None
    dataset_id: np.ndarray | None = None
    branch_id: np.ndarray | None = None
    episode_id: np.ndarray | None = None
    frame_index: np.ndarray | None = None

    def with_metadata(self, episode_id: np.ndarray, frame_index: np.ndarray) -> VLABatch:
        return dataclasses.replace(self, episode_id=episode_id, frame_index=np.asarray(frame_index, np.int32))

    def device_arrays(self) -> VLABatch:
        """Without the host-side metadata (what goes to the devices)."""
        return dataclasses.replace(self, episode_id=None, frame_index=None)

    @classmethod
    def fake(cls, batch_size: int = 2, *, image_size: int = 28, prefix_len: int = 8, horizon: int = 4,
             action_dim: int = 2, first_action_id: int = 300, seed: int = 0) -> VLABatch:
        """A well-formed training batch of random content (tests): BOS, a random prompt, "\\n", then action
        tokens and EOS, every step real."""
        rng = np.random.default_rng(seed)
        suffix = horizon * action_dim + 1
        length = prefix_len + suffix
        tokens = np.zeros((batch_size, length), np.int32)
        tokens[:, 0] = vocab.BOS_ID
        tokens[:, 1:prefix_len] = rng.integers(4, 100, (batch_size, prefix_len - 1))
        tokens[:, prefix_len:length - 1] = first_action_id + rng.integers(0, 8, (batch_size, suffix - 1))
        tokens[:, -1] = vocab.EOS_ID
        mask_ar = np.arange(length)[None].repeat(batch_size, 0) >= prefix_len
        return cls(image=rng.integers(0, 256, (batch_size, image_size, image_size, 3), dtype=np.uint8),
                   tokens=tokens, input_mask=np.ones((batch_size, length), bool), mask_ar=mask_ar,
                   loss_mask=mask_ar.copy(),
                   actions=rng.uniform(-1, 1, (batch_size, horizon, action_dim)).astype(np.float32),
                   action_mask=np.ones((batch_size, horizon), bool),
                   dataset_id=np.zeros(batch_size, np.int32), branch_id=np.zeros(batch_size, np.int32))


class PromptEncoder:
    """Text tokenizer + prompt template with a cache (instructions repeat a lot within a dataset)."""

    def __init__(self, spec: TokenizerSpec, max_cache: int = 100_000):
        self.spec = spec
        self.text = TextTokenizer(spec.spm_model)
        self._cache: dict[str, list[int]] = {}
        self._max_cache = max_cache

    def __call__(self, instruction: str) -> list[int]:
        ids = self._cache.get(instruction)
        if ids is None:
            ids = self.text.encode(self.spec.prompt_template.format(instruction=instruction.strip()))
            if len(self._cache) < self._max_cache:
                self._cache[instruction] = ids
        return ids


def make_model_inputs(
    images: np.ndarray,
    instructions: Sequence[str | bytes],
    actions: np.ndarray | None,
    *,
    encoder: PromptEncoder,
    action_mask: np.ndarray | None = None,
    image_mask: np.ndarray | None = None,
    dataset_id: np.ndarray | None = None,
    branch_id: np.ndarray | None = None,
) -> VLABatch:
    """Raw frames + instructions (+ normalized actions) -> the model-ready batch (module docstring).

    Args:
      images: uint8 [B, h, w, 3] or [B, T, h, w, 3].
      instructions: B strings (bytes are decoded as UTF-8).
      actions: float [B, H, D] normalized action chunks, or None at serving time.
      encoder: the prompt encoder built from the checkpoint's TokenizerSpec.
      action_mask: bool [B, H]; default all True.
      image_mask: bool [B, T] for windowed images; default all True.
    """
    images = np.asarray(images)
    if images.dtype != np.uint8 or images.ndim not in (4, 5) or images.shape[-1] != 3:
        raise ValueError(f"images must be uint8 [B, h, w, 3] or [B, T, h, w, 3], got {images.dtype} {images.shape}")
    b = images.shape[0]
    if len(instructions) != b:
        raise ValueError(f"{len(instructions)} instructions for {b} images")
    texts = [s.decode("utf-8") if isinstance(s, bytes) else s for s in instructions]
    prompts = [encoder(t) for t in texts]
    spec = encoder.spec
    out: dict[str, np.ndarray] = {"image": images}
    if images.ndim == 5:
        out["image_mask"] = np.ones(images.shape[:2], bool) if image_mask is None else np.asarray(image_mask, bool)
    if actions is None:
        text = build_text_batch(prompts, None, max_prefix_len=spec.max_prefix_len, max_suffix_len=0,
                                newline_id=encoder.text.newline_id)
    else:
        actions = np.asarray(actions, np.float32)
        tok = spec.action
        if actions.shape != (b, tok.horizon, tok.action_dim):
            raise ValueError(f"actions shape {actions.shape}, expected {(b, tok.horizon, tok.action_dim)}")
        step_valid = np.ones((b, tok.horizon), bool) if action_mask is None else np.asarray(action_mask, bool)
        action_ids = tok.encode(actions)  # [B, H*D]
        text = build_text_batch(prompts, [a.tolist() for a in action_ids], max_prefix_len=spec.max_prefix_len,
                                max_suffix_len=spec.max_suffix_len, newline_id=encoder.text.newline_id)
        # Action tokens of padded chunk steps carry no target.
        token_valid = np.repeat(step_valid, tok.action_dim, axis=1)  # [B, H*D]
        cols = text["prefix_len"][:, None] + np.arange(tok.num_tokens)[None, :]
        rows = np.arange(b)[:, None]
        text["loss_mask"][rows, cols] &= token_valid
        out["actions"] = actions
        out["action_mask"] = step_valid
    for k in ("tokens", "input_mask", "mask_ar", "loss_mask"):
        out[k] = text[k]
    if dataset_id is not None:
        out["dataset_id"] = np.asarray(dataset_id, np.int32)
    if branch_id is not None:
        out["branch_id"] = np.asarray(branch_id, np.int32)
    return VLABatch(**out)


def with_prompts_of(batch: VLABatch, source: jax.Array) -> VLABatch:
    """Example i's image and suffix after example source[i]'s prompt: a training batch with swapped instructions
    (the input-dependence probe of cast_jax.tasks.vla). Pure jax, usable under jit.

    Each row's prefix (BOS, prompt, newline) is replaced by `source`'s; its suffix moves to start right after the
    new prefix, which always fits: prefixes are at most max_prefix_len and L = max_prefix_len + max_suffix_len.

    Args:
      batch: a training batch (tokens, input_mask, mask_ar, loss_mask [B, L]).
      source: int [B], the example whose prompt row i gets.
    """
    prefix = batch.input_mask & ~batch.mask_ar  # [B, L], left-packed
    length = prefix.sum(axis=1)  # [B]
    new_length = length[source]
    p = jnp.arange(batch.tokens.shape[1])[None, :]  # [1, L]
    in_prefix = p < new_length[:, None]
    k = p - new_length[:, None] + length[:, None]  # where row i's own suffix token for position p sits
    inside = k < batch.tokens.shape[1]
    k = jnp.clip(k, 0, batch.tokens.shape[1] - 1)

    def shifted(x):
        return jnp.where(inside, jnp.take_along_axis(x, k, axis=1), jnp.zeros_like(x))

    return dataclasses.replace(
        batch,
        tokens=jnp.where(in_prefix, batch.tokens[source], shifted(batch.tokens)),
        input_mask=jnp.where(in_prefix, True, shifted(batch.input_mask)),
        mask_ar=jnp.where(in_prefix, False, shifted(batch.mask_ar)),
        loss_mask=jnp.where(in_prefix, False, shifted(batch.loss_mask)),
    )
