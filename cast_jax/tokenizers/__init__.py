"""Tokenizers: vocabulary layout, action bins, sentencepiece text and the prefix/suffix builder."""

from cast_jax.tokenizers.action import BinActionTokenizer
from cast_jax.tokenizers.prompt import build_text_batch, build_text_sequence
from cast_jax.tokenizers.text import TextTokenizer
from cast_jax.tokenizers.vocab import VocabLayout

__all__ = ["BinActionTokenizer", "TextTokenizer", "VocabLayout", "build_text_batch", "build_text_sequence"]
