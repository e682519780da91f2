"""Training a small sentencepiece model with PaliGemma's special ids (tests, demos, new robots' vocabularies).

The official Gemma tokenizer cannot be downloaded here; a model trained with the same special-id layout
exercises every code path that the real one does.
"""

from __future__ import annotations

import hashlib
import io
from collections.abc import Iterable, Sequence
from pathlib import Path

import sentencepiece as spm


def train_sentencepiece(corpus: Iterable[str], out_path: str | Path, vocab_size: int = 256) -> Path:
    """Trains a BPE model with pad 0, eos 1, bos 2, unk 3 and a single piece for "\\n"; returns its path."""
    out_path = Path(out_path)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    model = io.BytesIO()
    spm.SentencePieceTrainer.Train(
        sentence_iterator=iter(list(corpus)),
        model_writer=model,
        model_type="bpe",
        vocab_size=vocab_size,
        pad_id=0,
        eos_id=1,
        bos_id=2,
        unk_id=3,
        user_defined_symbols=["\n"],
        normalization_rule_name="identity",
        add_dummy_prefix=False,  # as in Gemma's tokenizer, so "\n" stays one piece
        remove_extra_whitespaces=False,
        byte_fallback=True,
        hard_vocab_limit=False,
        character_coverage=1.0,
        minloglevel=2,  # errors only: the trainer otherwise prints its whole spec and progress
    )
    out_path.write_bytes(model.getvalue())
    return out_path


def cached_sentencepiece(corpus: Sequence[str], vocab_size: int, cache_dir: str | Path) -> bytes:
    """The serialized model `train_sentencepiece` makes of `corpus`, trained once per (corpus, size) and
    kept under `cache_dir`/tokenizers/."""
    key = hashlib.sha256("\n".join(corpus).encode() + str(vocab_size).encode()).hexdigest()[:16]
    path = Path(cache_dir).expanduser() / "tokenizers" / f"{key}.model"
    if not path.is_file():
        train_sentencepiece(corpus, path, vocab_size=vocab_size)
    return path.read_bytes()
