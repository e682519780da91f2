"""PaliGemma's vocabulary layout, and where cast_jax puts its action tokens.

Row layout of the (tied) token embedding::

    [0, 256000)            Gemma sentencepiece pieces (pad 0, eos 1, bos 2, unk 3, "\\n" 108)
    [256000, 257024)       <loc0000> .. <loc1023>
    [257024, 257152)       <seg000> .. <seg127>
    257152                 <image>   (Hugging Face's image placeholder; never embedded)
    [257153, 257153 + N)   <act0000> .. <actN-1>   (cast_jax's action bins)
    ... padding rows up to a multiple of 128, so the vocabulary axis shards evenly.

A model without action tokens keeps exactly the 257152 rows of the official checkpoints.
"""

from __future__ import annotations

import dataclasses

PAD_ID = 0
EOS_ID = 1
BOS_ID = 2
UNK_ID = 3
NEWLINE_ID = 108  # "\n" in PaliGemma's tokenizer; prompts end with their tokenizer's own (TextTokenizer.newline_id)
BASE_VOCAB_SIZE = 257_152
IMAGE_TOKEN_ID = 257_152
VOCAB_PAD_MULTIPLE = 128


def round_up(n: int, multiple: int) -> int:
    return -(-n // multiple) * multiple


@dataclasses.dataclass(frozen=True)
class VocabLayout:
    """Embedding-row layout for a base vocabulary plus `num_action_tokens` action bins.

    Attributes:
      base_size: rows of the pretrained vocabulary (257152 for PaliGemma; smaller in tests).
      num_action_tokens: N extra rows, one per action bin.
      pad_multiple: the total row count is rounded up to this multiple when N > 0.
    """

    base_size: int = BASE_VOCAB_SIZE
    num_action_tokens: int = 0
    pad_multiple: int = VOCAB_PAD_MULTIPLE

    def __post_init__(self):
        if self.base_size <= NEWLINE_ID:
            raise ValueError(f"base_size must exceed the special ids (> {NEWLINE_ID}), got {self.base_size}")
        if self.num_action_tokens < 0:
            raise ValueError(f"num_action_tokens must be >= 0, got {self.num_action_tokens}")

    @property
    def image_token_id(self) -> int:
        return self.base_size

    @property
    def first_action_id(self) -> int:
        """Id of <act0000>: right after <image>."""
        return self.base_size + 1

    @property
    def num_rows(self) -> int:
        """Total embedding rows. Without action tokens: exactly `base_size` (official checkpoints)."""
        if self.num_action_tokens == 0:
            return self.base_size
        return round_up(self.first_action_id + self.num_action_tokens, self.pad_multiple)

    def action_ids(self) -> range:
        return range(self.first_action_id, self.first_action_id + self.num_action_tokens)

    def action_token_strings(self) -> list[str]:
        width = max(4, len(str(self.num_action_tokens - 1)))
        return [f"<act{i:0{width}d}>" for i in range(self.num_action_tokens)]
