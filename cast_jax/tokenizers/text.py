"""Text tokenizer around a sentencepiece model file, checked against PaliGemma's special ids."""

from __future__ import annotations

from pathlib import Path

import sentencepiece as spm

from cast_jax.tokenizers import vocab


class TextTokenizer:
    """Sentencepiece tokenizer with PaliGemma's conventions (pad 0, eos 1, bos 2, one piece for "\\n").

    Holds the loaded model (real state), so it is a class. Encoding never adds BOS/EOS by itself; the
    prompt builder places them.
    """

    def __init__(self, model: str | Path | bytes):
        """`model`: a sentencepiece model file, or its serialized bytes (as checkpoints store it)."""
        if isinstance(model, bytes):
            self.model_path, self._model, where = None, model, "serialized sentencepiece model"
        else:
            self.model_path = Path(model)
            if not self.model_path.is_file():
                raise FileNotFoundError(f"sentencepiece model not found: {self.model_path}")
            self._model, where = self.model_path.read_bytes(), str(self.model_path)
        self._sp = spm.SentencePieceProcessor()
        try:
            self._sp.LoadFromSerializedProto(self._model)
        except (OSError, RuntimeError) as e:
            raise ValueError(f"{where} is not a sentencepiece model: {e}") from e
        found = {"pad": self._sp.pad_id(), "eos": self._sp.eos_id(), "bos": self._sp.bos_id()}
        expected = {"pad": vocab.PAD_ID, "eos": vocab.EOS_ID, "bos": vocab.BOS_ID}
        if found != expected:
            raise ValueError(f"{where}: special ids {found}, PaliGemma expects {expected}")
        newline = self._sp.EncodeAsIds("\n")
        if len(newline) != 1:
            raise ValueError(f"{where}: '\\n' must be a single piece, got ids {newline}")
        self.newline_id: int = newline[0]

    @property
    def vocab_size(self) -> int:
        return self._sp.GetPieceSize()

    def encode(self, text: str) -> list[int]:
        return self._sp.EncodeAsIds(text)

    def decode(self, ids: list[int]) -> str:
        return self._sp.DecodeIds([int(i) for i in ids if 0 <= i < self.vocab_size])

    def serialized_model(self) -> bytes:
        return self._model
