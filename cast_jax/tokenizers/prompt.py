"""PaliGemma's prefix/suffix text layout, shared by training and serving.

    text   = [BOS] + prompt + ["\\n"]   (prefix: mask_ar 0, bidirectional with the image tokens)
           + suffix + [EOS]             (suffix: mask_ar 1, causal; the loss is taken here only)
           + [PAD] ...                  (input_mask 0)

Image tokens precede the text inside the model, with mask_ar 0 and input_mask 1.

"\\n" is the tokenizer's own piece (`TextTokenizer.newline_id`, read from the sentencepiece model a checkpoint
embeds): 108 in PaliGemma's tokenizer, another id in the small ones cast_jax trains (`tokenizers.training`). So
the prefix is what Hugging Face's PaliGemmaProcessor builds with the same tokenizer (BOS + prompt + "\\n"
tokenized), whichever tokenizer a run used; there is no default id to fall back on.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from cast_jax.tokenizers import vocab


def build_text_sequence(
    prompt_ids: Sequence[int],
    suffix_ids: Sequence[int] | None,
    *,
    max_prefix_len: int,
    max_suffix_len: int = 0,
    newline_id: int,
) -> dict[str, np.ndarray]:
    """Lays out one example.

    Args:
      prompt_ids: the instruction's text token ids (no BOS).
      suffix_ids: target ids (e.g. action tokens), EOS is appended; None at inference time.
      max_prefix_len: room for BOS + prompt + "\\n"; a longer prompt is truncated (see `truncated`).
      max_suffix_len: room for suffix + EOS; must hold the whole suffix (targets are never cut).
      newline_id: the tokenizer's id of "\\n" (`TextTokenizer.newline_id`), which ends the prefix.

    Returns:
      dict of [L] arrays with L = max_prefix_len + max_suffix_len: `tokens` int32, `input_mask`,
      `mask_ar`, `loss_mask` bool, plus `prefix_len` and `truncated` scalars.
    """
    room = max_prefix_len - 2
    if room < 0:
        raise ValueError(f"max_prefix_len must be >= 2 (BOS and newline), got {max_prefix_len}")
    prefix = [vocab.BOS_ID, *list(prompt_ids)[:room], newline_id]
    suffix = [] if suffix_ids is None else [*suffix_ids, vocab.EOS_ID]
    if len(suffix) > max_suffix_len:
        raise ValueError(f"suffix of {len(suffix)} tokens (with EOS) exceeds max_suffix_len={max_suffix_len}")
    length = max_prefix_len + max_suffix_len
    n_real = len(prefix) + len(suffix)
    tokens = np.full(length, vocab.PAD_ID, np.int32)
    tokens[:n_real] = prefix + suffix
    positions = np.arange(length)
    is_suffix = (positions >= len(prefix)) & (positions < n_real)
    return {
        "tokens": tokens,
        "input_mask": positions < n_real,
        "mask_ar": is_suffix,
        "loss_mask": is_suffix,
        "prefix_len": np.int32(len(prefix)),
        "truncated": np.bool_(len(prompt_ids) > room),
    }


def build_text_batch(
    prompts: Sequence[Sequence[int]],
    suffixes: Sequence[Sequence[int]] | None,
    **kwargs,
) -> dict[str, np.ndarray]:
    """Stacks `build_text_sequence` over a batch: every value gains a leading [B] axis."""
    per_example = [
        build_text_sequence(p, None if suffixes is None else suffixes[i], **kwargs)
        for i, p in enumerate(prompts)
    ]
    return {k: np.stack([e[k] for e in per_example]) for k in per_example[0]}
