"""Opening any PaliGemma checkpoint (big_vision .npz or HF directory) into cast_jax's tree, strictly.

Every key the model needs must be there with its shape, and nothing else may be; the only thing filled in
is the new embedding rows of a larger vocabulary (action tokens), which is reported in `Checkpoint.notes`.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import jax

from cast_jax import fs
from cast_jax.models.paligemma import PaliGemmaConfig
from cast_jax.tokenizers.action import BinActionTokenizer
from cast_jax.tokenizers.vocab import VocabLayout
from cast_jax.weights import big_vision, hf, mapping
from cast_jax.weights.action_rows import fit_embedding
from cast_jax.weights.errors import CheckpointError, check_keys_and_shapes
from cast_jax.weights.tree import LazyTensor, expected_shapes, flatten, unflatten

BIG_VISION, HF = "big_vision", "hf"


@dataclasses.dataclass(frozen=True)
class Checkpoint:
    """A checked checkpoint, fitted to `config`; tensors (our paths) are read when loaded."""

    path: Path | str  # a str for a remote URL
    format: str
    config: PaliGemmaConfig
    tensors: dict[str, LazyTensor]
    action_tokenizer: BinActionTokenizer | None
    notes: tuple[str, ...]

    def params(self, dtype: str | None = None) -> dict[str, Any]:
        """The parameter tree as numpy arrays (cast to `dtype` if given), for `PaliGemma.apply`."""
        cast = (lambda a: a.astype(dtype)) if dtype is not None else (lambda a: a)
        return unflatten({k: cast(t.load()) for k, t in self.tensors.items()})


def detect_format(path: str | Path) -> str:
    """A .npz file is big_vision; a directory with config.json is HF. Local or remote (gs://...)."""
    try:
        if str(path).endswith(".npz") and fs.isfile(path):
            return BIG_VISION
        is_dir = fs.isdir(path)
        if is_dir and fs.isfile(fs.join(path, hf.CONFIG)):
            return HF
        present = is_dir or fs.exists(path)
    except Exception as e:  # a remote filesystem's errors: no permission on the bucket, no credentials
        raise CheckpointError(f"{path}: cannot be read ({type(e).__name__}: {e})") from e
    if is_dir:
        raise CheckpointError(f"{path}: not a Hugging Face PaliGemma directory (no {hf.CONFIG})")
    if not present:
        raise CheckpointError(f"{path}: no such file or directory")
    raise CheckpointError(f"{path}: unknown checkpoint format (expected a .npz file or an HF directory)")


def _with_vocab(config: PaliGemmaConfig, num_action_tokens: int | None) -> PaliGemmaConfig:
    if num_action_tokens is None:
        return config
    return dataclasses.replace(config, vocab=VocabLayout(config.vocab.base_size, num_action_tokens,
                                                         config.vocab.pad_multiple))


def _check_same_model(source: str, stored: PaliGemmaConfig, given: PaliGemmaConfig) -> None:
    diffs = [f"{name}: stored {a}, given {b}" for name, a, b in (
        ("vision", stored.vision, given.vision), ("text", stored.text, given.text),
        ("base vocabulary (<image> id)", stored.vocab.base_size, given.vocab.base_size)) if a != b]
    if diffs:
        raise CheckpointError(f"{source}: the checkpoint's config differs from the given one: " + "; ".join(diffs))


def open_checkpoint(
    path: str | Path,
    config: PaliGemmaConfig | None = None,
    *,
    num_action_tokens: int | None = None,
    base_vocab_size: int | None = None,
    seed: int = 0,
) -> Checkpoint:
    """Opens and checks a checkpoint; reads headers only (tensors load on demand).

    Args:
      path: a big_vision .npz or an HF PaliGemma directory.
      config: the model to load into. Default: the HF config.json, or the sizes a .npz implies.
      num_action_tokens: with `config` None, the action tokens of the target vocabulary (default: as
        stored: an HF directory's action_tokenizer.json, none for a .npz).
      base_vocab_size: with `config` None, where a .npz's base vocabulary ends (see big_vision.infer_config).
      seed: for the new embedding rows.

    Raises:
      CheckpointError: unreadable or foreign files, missing / unexpected / wrongly shaped tensors, a
        vocabulary smaller than the checkpoint's.
    """
    fmt = detect_format(path)
    path = str(path) if fs.is_remote(path) else Path(path)
    action = None
    if fmt == BIG_VISION:
        stored = big_vision.read_npz(path)
        found = {k: t.shape for k, t in stored.items()}
        if config is None:
            config = big_vision.infer_config(found, source=str(path), base_vocab_size=base_vocab_size,
                                             num_action_tokens=num_action_tokens or 0)
        expected = expected_shapes(config)
        check_keys_and_shapes(str(path), expected, found, allow_shape={mapping.EMBEDDING: "vocabulary rows"})
        meaningful_rows = stored[mapping.EMBEDDING].shape[0]
        tensors = {k: stored[k] for k in expected}
    else:
        directory = hf.read_hf_dir(path)
        action = directory.action_tokenizer
        if config is None:
            config = _with_vocab(directory.config, num_action_tokens)
        else:
            _check_same_model(fs.join(path, hf.CONFIG), directory.config, config)
        expected = expected_shapes(config)
        found = {k: t.shape for k, t in directory.tensors.items()}
        check_keys_and_shapes(str(path), mapping.hf_shapes(expected), found,
                              allow_shape={mapping.HF_EMBEDDING: "vocabulary rows"})
        rows = found[mapping.HF_EMBEDDING][0]
        tensors = mapping.from_hf(directory.tensors, {**expected, mapping.EMBEDDING: (rows, config.text.width)})
        # Same layout: keep every row (padding included); otherwise only the trained rows carry over.
        same_layout = directory.config.vocab == config.vocab and rows == config.vocab.num_rows
        meaningful_rows = rows if same_layout else directory.meaningful_rows
        if action is not None and config.vocab.num_action_tokens != action.num_bins:
            action = None  # the stored bins do not describe the new vocabulary
    width = tensors[mapping.EMBEDDING].shape[1]
    if width != config.text.width:
        raise CheckpointError(f"{path}: embedding width {width}, the model's is {config.text.width}")
    tensors[mapping.EMBEDDING], fit = fit_embedding(
        tensors[mapping.EMBEDDING], config.vocab, meaningful_rows=meaningful_rows, source=str(path), seed=seed
    )
    return Checkpoint(path, fmt, config, tensors, action, tuple(fit.describe(config.vocab)))


def load_params(
    path: str | Path, config: PaliGemmaConfig | None = None, *, dtype: str | None = None, **kwargs: Any
) -> tuple[dict[str, Any], Checkpoint]:
    """`open_checkpoint(path, config, **kwargs)` and its parameters as a numpy tree (see Checkpoint.params)."""
    checkpoint = open_checkpoint(path, config, **kwargs)
    return checkpoint.params(dtype), checkpoint


def _lazy_tree(params: Mapping[str, Any], config: PaliGemmaConfig) -> dict[str, LazyTensor]:
    """In-memory params -> LazyTensors, checked against the config (so a wrong tree never gets written)."""
    flat = {k: LazyTensor.of(v) for k, v in flatten(params).items()}
    check_keys_and_shapes("params", expected_shapes(config), {k: t.shape for k, t in flat.items()})
    return flat


def save_hf(
    params: Mapping[str, Any], config: PaliGemmaConfig, dst: str | Path, **kwargs: Any
) -> Path:
    """Writes params as an HF PaliGemma directory; kwargs as `hf.write_hf_dir` (dtype, tokenizer, ...)."""
    params = jax.device_get(params)
    return hf.write_hf_dir(_lazy_tree(params, config), config, dst, **kwargs)


def save_npz(
    params: Mapping[str, Any], config: PaliGemmaConfig, dst: str | Path, **kwargs: Any
) -> Path:
    """Writes params as a big_vision .npz; kwargs as `big_vision.write_npz` (dtype, progress)."""
    params = jax.device_get(params)
    return big_vision.write_npz(_lazy_tree(params, config), dst, **kwargs)

