"""big_vision checkpoints: one .npz with flat "/"-joined keys under ``params/``, scanned layers stacked.

Arrays are read lazily (a header first, the data when asked for). bfloat16 arrays are stored by numpy as
the 2-byte void type 'V2' and re-viewed as bfloat16 on reading. The file may be remote (gs://...): the zip is
read through a seekable file object (cast_jax.fs), so only the central directory, the headers and then one
array at a time cross the network; an 11 GB checkpoint is never held in memory or copied whole.
"""

from __future__ import annotations

import math
import os
import zipfile
from collections.abc import Mapping
from pathlib import Path

import ml_dtypes
import numpy as np
from tqdm import tqdm

from cast_jax import fs
from cast_jax.models.gemma import GemmaConfig
from cast_jax.models.paligemma import PaliGemmaConfig
from cast_jax.models.siglip import SigLIPConfig
from cast_jax.tokenizers.vocab import BASE_VOCAB_SIZE, VocabLayout
from cast_jax.weights.errors import CheckpointError
from cast_jax.weights.tree import LazyTensor, Shape

PREFIX = "params/"
_BF16 = np.dtype(ml_dtypes.bfloat16)


def _stored_dtype(dtype: np.dtype) -> np.dtype:
    return _BF16 if dtype == np.dtype("V2") else dtype


def _read_header(zf: zipfile.ZipFile, member: str) -> tuple[Shape, np.dtype]:
    with zf.open(member) as f:
        version = np.lib.format.read_magic(f)
        read = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
        shape, _, dtype = read(f)
    return tuple(shape), _stored_dtype(dtype)


def _read_array(path: str, member: str) -> np.ndarray:
    with fs.open_file(path, "rb") as raw, zipfile.ZipFile(raw) as zf, zf.open(member) as f:
        array = np.lib.format.read_array(f, allow_pickle=False)
    return array.view(_BF16) if array.dtype == np.dtype("V2") else array


def read_npz(path: str | Path) -> dict[str, LazyTensor]:
    """A big_vision .npz (local or remote) -> our path -> LazyTensor (keys without `params/`), reading only
    the headers.

    Raises:
      CheckpointError: the file is not a readable .npz (e.g. truncated), or holds no `params/` keys.
    """
    path = str(path)
    try:
        with fs.open_file(path, "rb") as raw, zipfile.ZipFile(raw) as zf:
            members = [m for m in zf.namelist() if m.endswith(".npy")]
            headers = {m: _read_header(zf, m) for m in members}
    except (zipfile.BadZipFile, OSError, ValueError, EOFError) as e:
        raise CheckpointError(f"{path}: not a readable .npz file (truncated or not a zip of arrays): {e}") from e
    except Exception as e:  # a remote filesystem's own errors (tf.errors.*): denied, gone mid-read
        raise CheckpointError(f"{path}: cannot be read ({type(e).__name__}: {e})") from e
    keys = {m[: -len(".npy")]: m for m in members}
    foreign = sorted(k for k in keys if not k.startswith(PREFIX))
    if foreign or not keys:
        raise CheckpointError(
            f"{path}: not a big_vision checkpoint: every key must start with {PREFIX!r}; found "
            f"{foreign[:10] or 'no arrays'}{' ...' if len(foreign) > 10 else ''}"
        )
    return {
        key[len(PREFIX):]: LazyTensor(*headers[member], load=lambda member=member: _read_array(path, member))
        for key, member in keys.items()
    }


def write_npz(
    tensors: Mapping[str, LazyTensor], path: str | Path, *, dtype: str | None = None, progress: bool = False
) -> Path:
    """Writes our tensors as a big_vision .npz, one array in memory at a time (atomically: temp file + rename).

    `dtype` ("float32", "bfloat16") casts every array; None keeps each stored dtype.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    try:
        with zipfile.ZipFile(tmp, "w", zipfile.ZIP_STORED, allowZip64=True) as zf:
            for key, tensor in tqdm(tensors.items(), desc=f"writing {path.name}", unit="tensor", disable=not progress):
                array = tensor.load()
                if dtype is not None:
                    array = array.astype(dtype)
                with zf.open(f"{PREFIX}{key}.npy", "w", force_zip64=True) as f:
                    np.lib.format.write_array(f, np.ascontiguousarray(array), allow_pickle=False)
                del array
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


def _shape(shapes: Mapping[str, Shape], key: str, source: str) -> Shape:
    if key not in shapes:
        raise CheckpointError(f"{source}: not a PaliGemma big_vision checkpoint: no {PREFIX}{key}")
    return shapes[key]


def infer_config(
    shapes: Mapping[str, Shape],
    *,
    source: str,
    base_vocab_size: int | None = None,
    num_action_tokens: int = 0,
) -> PaliGemmaConfig:
    """The model sizes implied by a big_vision checkpoint's shapes (the .npz stores no config).

    The embedding's row count does not say where the base vocabulary ends, so `base_vocab_size` defaults to
    PaliGemma's 257152 (or to all rows, for a smaller, e.g. test, vocabulary).
    """
    patch, _, _, vit_width = _shape(shapes, "img/embedding/kernel", source)
    num_patches = _shape(shapes, "img/pos_embedding", source)[1]
    vit_depth, _, vit_heads, _ = _shape(shapes, "img/Transformer/encoderblock/MultiHeadDotProductAttention_0/"
                                                 "query/kernel", source)
    vit_mlp = _shape(shapes, "img/Transformer/encoderblock/MlpBlock_0/Dense_0/kernel", source)[-1]
    side = math.isqrt(num_patches)
    if side * side != num_patches:
        raise CheckpointError(f"{source}: {num_patches} position embeddings is not a square grid of patches")
    rows, width = _shape(shapes, "llm/embedder/input_embedding", source)
    depth, _, _, mlp_dim = _shape(shapes, "llm/layers/mlp/gating_einsum", source)
    if "llm/layers/attn/qkv_einsum/w" in shapes:
        _, _, num_heads, _, head_dim = shapes["llm/layers/attn/qkv_einsum/w"]
        num_kv_heads = num_heads
    else:
        _, num_heads, _, head_dim = _shape(shapes, "llm/layers/attn/q_einsum/w", source)
        num_kv_heads = _shape(shapes, "llm/layers/attn/kv_einsum/w", source)[2]
    if base_vocab_size is None:
        base_vocab_size = BASE_VOCAB_SIZE if rows >= BASE_VOCAB_SIZE else rows
    return PaliGemmaConfig(
        vision=SigLIPConfig(image_size=side * patch, patch_size=patch, width=vit_width, depth=vit_depth,
                            mlp_dim=vit_mlp, num_heads=vit_heads),
        text=GemmaConfig(width=width, depth=depth, mlp_dim=mlp_dim, num_heads=num_heads, num_kv_heads=num_kv_heads,
                         head_dim=head_dim),
        vocab=VocabLayout(base_size=base_vocab_size, num_action_tokens=num_action_tokens),
    )
