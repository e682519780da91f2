"""Hugging Face tokenizer files for a sentencepiece model plus <image> and the action tokens.

Written from the sentencepiece model alone (no transformers): ``tokenizer.json`` (a byte-fallback BPE,
the way transformers builds Gemma's tokenizer), ``tokenizer_config.json``, ``special_tokens_map.json`` and a
copy of the model as ``tokenizer.model``. The added tokens get exactly the ids of the vocabulary layout.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

import sentencepiece as spm

from cast_jax.tokenizers.text import TextTokenizer
from cast_jax.tokenizers.vocab import VocabLayout
from cast_jax.weights.errors import CheckpointError

# sentencepiece_model.proto: ModelProto.pieces = 1; SentencePiece.type = 3 (1 normal, 2 unknown, 3 control,
# 4 user defined, 5 unused, 6 byte). The piece types are not exposed by the sentencepiece API, and its
# generated protobuf module is tied to one protobuf version, so the few fields needed are read directly.
_CONTROL, _USER_DEFINED = 3, 4


def _varint(data: bytes, pos: int) -> tuple[int, int]:
    value, shift = 0, 0
    while True:
        byte = data[pos]
        pos += 1
        value |= (byte & 0x7F) << shift
        if byte < 0x80:
            return value, pos
        shift += 7


def _fields(data: bytes):
    """(field number, wire type, value) of a protobuf message; length-delimited values as bytes."""
    pos = 0
    while pos < len(data):
        key, pos = _varint(data, pos)
        number, wire = key >> 3, key & 7
        if wire == 0:
            value, pos = _varint(data, pos)
        elif wire == 1:
            value, pos = data[pos:pos + 8], pos + 8
        elif wire == 2:
            length, pos = _varint(data, pos)
            value, pos = data[pos:pos + length], pos + length
        elif wire == 5:
            value, pos = data[pos:pos + 4], pos + 4
        else:
            raise ValueError(f"unsupported protobuf wire type {wire}")
        yield number, wire, value


def piece_types(model: bytes) -> list[int]:
    """The type of every piece of a serialized sentencepiece model, in id order."""
    types = []
    for number, wire, value in _fields(model):
        if number == 1 and wire == 2:
            types.append(next((v for n, w, v in _fields(value) if n == 3 and w == 0), 1))
    return types


def _added(token_id: int, content: str, *, special: bool) -> dict[str, Any]:
    return {"id": token_id, "content": content, "single_word": False, "lstrip": False, "rstrip": False,
            "normalized": False, "special": special}


def _prepend_bos(bos: str, bos_id: int) -> dict[str, Any]:
    """Gemma's default: BOS before each sequence (PaliGemma's prompt format starts with it)."""
    piece = lambda seq: [{"SpecialToken": {"id": bos, "type_id": 0}}, {"Sequence": {"id": seq, "type_id": 0}}]
    return {"type": "TemplateProcessing", "single": piece("A"), "pair": piece("A") + piece("B"),
            "special_tokens": {bos: {"id": bos, "ids": [bos_id], "tokens": [bos]}}}


def tokenizer_json(sp: spm.SentencePieceProcessor, types: list[int], layout: VocabLayout) -> dict[str, Any]:
    """The `tokenizers` serialization: sentencepiece pieces as a BPE vocabulary, merges ordered by piece id."""
    vocab = {sp.IdToPiece(i): i for i in range(sp.GetPieceSize())}
    # Merges as transformers derives them for Gemma: every split of a piece into two pieces, by the id of the
    # merged piece (a BPE sentencepiece model's ids are its merge order). Special and byte pieces never merge.
    mergeable = {p for p, i in vocab.items() if types[i] == 1}
    merges = []
    for piece, piece_id in vocab.items():
        if piece not in mergeable:
            continue
        local = [(piece[:k], piece[k:]) for k in range(1, len(piece))
                 if piece[:k] in mergeable and piece[k:] in mergeable]
        local.sort(key=lambda lr: (vocab[lr[0]], vocab[lr[1]]))
        merges += [(piece_id, len(left), len(right), left, right) for left, right in local]
    merges.sort(key=lambda m: m[:3])
    added = [_added(i, sp.IdToPiece(i), special=types[i] == _CONTROL)
             for i in range(sp.GetPieceSize()) if types[i] in (_CONTROL, _USER_DEFINED)]
    added.append(_added(layout.image_token_id, "<image>", special=True))
    actions = zip(layout.action_ids(), layout.action_token_strings(), strict=True)
    added += [_added(i, s, special=True) for i, s in actions]
    return {
        "version": "1.0",
        "truncation": None,
        "padding": None,
        "added_tokens": added,
        "normalizer": {"type": "Replace", "pattern": {"String": " "}, "content": "▁"},
        "pre_tokenizer": None,
        "post_processor": _prepend_bos(sp.IdToPiece(sp.bos_id()), sp.bos_id()),
        "decoder": {"type": "Sequence", "decoders": [
            {"type": "Replace", "pattern": {"String": "▁"}, "content": " "},
            {"type": "ByteFallback"},
            {"type": "Fuse"},
        ]},
        "model": {"type": "BPE", "dropout": None, "unk_token": sp.IdToPiece(sp.unk_id()),
                  "continuing_subword_prefix": None, "end_of_word_suffix": None, "fuse_unk": True,
                  "byte_fallback": True, "ignore_merges": False, "vocab": vocab,
                  "merges": [[left, right] for *_, left, right in merges]},
    }


def write_tokenizer(spm_model: str | Path, layout: VocabLayout, dst: str | Path) -> list[Path]:
    """Writes the tokenizer files into `dst`; returns their paths.

    Raises:
      CheckpointError: the model lacks PaliGemma's special ids, or its piece count is not the layout's base
        vocabulary (the added tokens' ids would then disagree with the embedding rows).
    """
    try:
        text = TextTokenizer(spm_model)
    except (ValueError, FileNotFoundError) as e:
        raise CheckpointError(f"tokenizer {spm_model}: {e}") from e
    if text.vocab_size != layout.base_size:
        raise CheckpointError(
            f"tokenizer {spm_model} has {text.vocab_size} pieces but the model's base vocabulary has "
            f"{layout.base_size} rows: <image> and the action tokens would get the wrong ids"
        )
    model = Path(spm_model).read_bytes()
    sp = spm.SentencePieceProcessor(model_proto=model)
    types = piece_types(model)
    if len(types) != sp.GetPieceSize():
        raise CheckpointError(f"tokenizer {spm_model}: could not read its piece types")
    dst = Path(dst)
    dst.mkdir(parents=True, exist_ok=True)
    tokens = {"pad_token": sp.IdToPiece(sp.pad_id()), "eos_token": sp.IdToPiece(sp.eos_id()),
              "bos_token": sp.IdToPiece(sp.bos_id()), "unk_token": sp.IdToPiece(sp.unk_id())}
    extra = ["<image>", *layout.action_token_strings()]
    files = {
        "tokenizer.json": tokenizer_json(sp, types, layout),
        "tokenizer_config.json": {"tokenizer_class": "GemmaTokenizer", **tokens, "add_bos_token": True,
                                  "add_eos_token": False, "padding_side": "right",
                                  "additional_special_tokens": extra, "model_max_length": 1_000_000},
        "special_tokens_map.json": {**tokens, "additional_special_tokens": extra},
    }
    written = []
    for name, content in files.items():
        (dst / name).write_text(json.dumps(content, indent=2, ensure_ascii=False) + "\n")
        written.append(dst / name)
    shutil.copyfile(spm_model, dst / "tokenizer.model")
    return [*written, dst / "tokenizer.model"]
