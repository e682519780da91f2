"""Hugging Face PaliGemma directories: config.json, safetensors (single file or sharded index), tokenizer.

Reading and writing use numpy and safetensors only; transformers and torch are needed only to run the
exported model. Tensor names and reshapes come from `mapping`.
"""

from __future__ import annotations

import dataclasses
import json
import struct
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import ml_dtypes
import numpy as np
from safetensors import safe_open
from safetensors.numpy import save_file
from tqdm import tqdm

from cast_jax import fs
from cast_jax.models.gemma import GemmaConfig
from cast_jax.models.paligemma import PaliGemmaConfig
from cast_jax.models.siglip import LAYER_NORM_EPS, SigLIPConfig
from cast_jax.tokenizers.action import BinActionTokenizer
from cast_jax.tokenizers.vocab import VocabLayout
from cast_jax.weights import mapping
from cast_jax.weights.errors import CheckpointError
from cast_jax.weights.hf_processor import write_processor
from cast_jax.weights.hf_tokenizer import write_tokenizer
from cast_jax.weights.tree import LazyTensor, Shape

CONFIG = "config.json"
SINGLE = "model.safetensors"
INDEX = "model.safetensors.index.json"
ACTION_TOKENIZER = "action_tokenizer.json"
DEFAULT_MAX_SHARD_BYTES = 4 << 30

# Values transformers assumes for keys a PaliGemma config.json may leave out (the published ones do).
_TEXT_DEFAULTS = {"hidden_size": 2048, "num_hidden_layers": 18, "intermediate_size": 16_384,
                  "num_attention_heads": 8, "num_key_value_heads": 1, "head_dim": 256, "rms_norm_eps": 1e-6,
                  "hidden_act": "gelu_pytorch_tanh", "vocab_size": 257_152}
_VISION_DEFAULTS = {"hidden_size": 1152, "num_hidden_layers": 27, "intermediate_size": 4096,
                    "num_attention_heads": 16, "image_size": 224, "patch_size": 14, "layer_norm_eps": 1e-6,
                    "hidden_act": "gelu_pytorch_tanh", "vision_use_head": False}
_TANH_GELUS = ("gelu_pytorch_tanh", "gelu_fast", "gelu_new", "gelu")  # Gemma's "gelu" is the tanh form


# ----------------------------------------------------------------------------------------------- config


def config_to_hf(config: PaliGemmaConfig, dtype: str) -> dict[str, Any]:
    """Our config -> PaliGemma config.json (vocab sizes = embedding rows, <image> from the layout)."""
    t, v = config.text, config.vision
    rows = config.vocab.num_rows
    return {
        "architectures": ["PaliGemmaForConditionalGeneration"],
        "model_type": "paligemma",
        "dtype": dtype,
        "torch_dtype": dtype,  # transformers 4 spelling
        "hidden_size": t.width,
        "projection_dim": t.width,
        "image_token_index": config.vocab.image_token_id,
        "vocab_size": rows,
        "tie_word_embeddings": True,
        "text_config": {
            "model_type": "gemma", "hidden_size": t.width, "num_hidden_layers": t.depth,
            "intermediate_size": t.mlp_dim, "num_attention_heads": t.num_heads,
            "num_key_value_heads": t.num_kv_heads, "head_dim": t.head_dim, "vocab_size": rows,
            "rms_norm_eps": t.norm_eps, "hidden_act": "gelu_pytorch_tanh",
            # Both spellings of the RoPE base: transformers 4 reads the first, 5 the second.
            "rope_theta": t.rope_base, "rope_parameters": {"rope_type": "default", "rope_theta": t.rope_base},
            "max_position_embeddings": 8192, "pad_token_id": 0, "eos_token_id": 1, "bos_token_id": 2,
            "tie_word_embeddings": True, "num_image_tokens": v.num_patches,
        },
        "vision_config": {
            "model_type": "siglip_vision_model", "hidden_size": v.width, "num_hidden_layers": v.depth,
            "intermediate_size": v.mlp_dim, "num_attention_heads": v.num_heads, "image_size": v.image_size,
            "patch_size": v.patch_size, "num_channels": 3, "layer_norm_eps": LAYER_NORM_EPS,
            "hidden_act": "gelu_pytorch_tanh", "vision_use_head": False, "projection_dim": t.width,
            "num_image_tokens": v.num_patches,
        },
    }


def _rope_base(text: Mapping[str, Any]) -> float:
    params = text.get("rope_parameters") or {}
    if params.get("rope_type", "default") != "default":
        raise CheckpointError(f"unsupported RoPE type {params.get('rope_type')!r} (PaliGemma uses the default)")
    return float(params.get("rope_theta", text.get("rope_theta", 10_000.0)))


def config_from_hf(d: Mapping[str, Any], *, source: str, num_action_tokens: int = 0) -> PaliGemmaConfig:
    """A PaliGemma config.json -> our config; what cast_jax cannot represent is an error."""
    if d.get("model_type") != "paligemma":
        raise CheckpointError(f"{source}: not a PaliGemma config (model_type {d.get('model_type')!r})")
    text = {**_TEXT_DEFAULTS, **d.get("text_config", {})}
    vision = {**_VISION_DEFAULTS, **d.get("vision_config", {})}
    problems = []
    if text.get("model_type", "gemma") != "gemma":
        problems.append(f"text model {text['model_type']!r} (only Gemma 1, i.e. PaliGemma 1, is supported)")
    if text["hidden_act"] not in _TANH_GELUS:
        problems.append(f"text activation {text['hidden_act']!r}")
    if vision["hidden_act"] not in _TANH_GELUS:
        problems.append(f"vision activation {vision['hidden_act']!r}")
    if vision["vision_use_head"]:
        problems.append("vision_use_head=True (PaliGemma uses every patch token, without pooling)")
    if float(vision["layer_norm_eps"]) != LAYER_NORM_EPS:
        problems.append(f"vision layer_norm_eps {vision['layer_norm_eps']} (SigLIP uses {LAYER_NORM_EPS})")
    if text.get("final_logit_softcapping") is not None:
        problems.append("final_logit_softcapping")
    if d.get("projection_dim", text["hidden_size"]) != text["hidden_size"]:
        problems.append(f"projection_dim {d['projection_dim']} != text hidden_size {text['hidden_size']}")
    if problems:
        raise CheckpointError(f"{source}: unsupported PaliGemma config: " + "; ".join(problems))
    return PaliGemmaConfig(
        vision=SigLIPConfig(image_size=int(vision["image_size"]), patch_size=int(vision["patch_size"]),
                            width=vision["hidden_size"], depth=vision["num_hidden_layers"],
                            mlp_dim=vision["intermediate_size"], num_heads=vision["num_attention_heads"]),
        text=GemmaConfig(width=text["hidden_size"], depth=text["num_hidden_layers"],
                         mlp_dim=text["intermediate_size"], num_heads=text["num_attention_heads"],
                         num_kv_heads=text["num_key_value_heads"], head_dim=text["head_dim"],
                         rope_base=_rope_base(text), norm_eps=float(text["rms_norm_eps"])),
        vocab=VocabLayout(base_size=int(d.get("image_token_index", 257_152)), num_action_tokens=num_action_tokens),
    )


# ------------------------------------------------------------------------------------------------ read


@dataclasses.dataclass(frozen=True)
class HFDirectory:
    """What an HF directory holds: tensors by canonical HF name (lazy), its config and action tokenizer."""

    path: Path | str  # a str for a remote URL
    tensors: dict[str, LazyTensor]
    config: PaliGemmaConfig
    action_tokenizer: BinActionTokenizer | None

    @property
    def meaningful_rows(self) -> int:
        """Leading embedding rows that are trained tokens; beyond them lie <image> and padding."""
        if self.action_tokenizer is None:
            return self.config.vocab.base_size
        return self.action_tokenizer.first_token_id + self.action_tokenizer.num_bins


def _shard_files(path: str) -> list[str]:
    index, single = fs.join(path, INDEX), fs.join(path, SINGLE)
    if fs.isfile(index):
        try:
            weight_map = json.loads(fs.read_text(index))["weight_map"]
        except (json.JSONDecodeError, KeyError, TypeError) as e:
            raise CheckpointError(f"{index}: not a safetensors index (no weight_map): {e}") from e
        files = sorted({fs.join(path, f) for f in weight_map.values()})
        missing = [f for f in files if not fs.isfile(f)]
        if missing:
            raise CheckpointError(f"{index} names shard(s) that do not exist: {missing}")
        return files
    if fs.isfile(single):
        return [single]
    raise CheckpointError(f"{path}: no {SINGLE} or {INDEX}")


_SAFETENSORS_DTYPES = {"F32": np.dtype(np.float32), "F16": np.dtype(np.float16), "F64": np.dtype(np.float64),
                       "BF16": np.dtype(ml_dtypes.bfloat16)}


def _checked_dtype(file: str, name: str, dtype: str) -> np.dtype:
    if dtype not in _SAFETENSORS_DTYPES:
        raise CheckpointError(f"{file}: tensor {name} has dtype {dtype}; expected a float type")
    return _SAFETENSORS_DTYPES[dtype]


def _local_tensors(file: str) -> dict[str, LazyTensor]:
    """name -> LazyTensor of a local safetensors file (safetensors memory-maps it)."""
    out = {}
    with safe_open(file, framework="np") as handle:
        for name in handle.keys():  # noqa: SIM118 (a safe_open handle is not a mapping)
            view = handle.get_slice(name)

            def load(name: str = name) -> np.ndarray:
                with safe_open(file, framework="np") as f:
                    return f.get_tensor(name)

            out[name] = LazyTensor(tuple(view.get_shape()), _checked_dtype(file, name, view.get_dtype()), load)
    return out


def _remote_tensors(file: str) -> dict[str, LazyTensor]:
    """The same for a remote file, streamed: the header (8-byte little-endian length, then JSON) first, each
    tensor's byte range [begin, end) after it when loaded. safetensors itself can only open local files."""
    with fs.open_file(file, "rb") as f:
        (length,) = struct.unpack("<Q", f.read(8))
        if length > 100 * 2**20:
            raise ValueError(f"header of {length} bytes")
        header = json.loads(f.read(length))
    base = 8 + length
    out = {}
    for name, info in header.items():
        if name == "__metadata__":
            continue
        dtype, shape = _checked_dtype(file, name, info["dtype"]), tuple(info["shape"])
        begin, end = info["data_offsets"]

        def load(begin: int = begin, end: int = end, dtype: np.dtype = dtype, shape: Shape = shape) -> np.ndarray:
            with fs.open_file(file, "rb") as f:
                f.seek(base + begin)
                data = f.read(end - begin)
            return np.frombuffer(data, dtype).reshape(shape)

        out[name] = LazyTensor(shape, dtype, load)
    return out


def read_hf_dir(path: str | Path) -> HFDirectory:
    """Opens an HF PaliGemma directory (local or remote), reading only the headers of its safetensors files.

    The tied output head, when stored, is checked against the embedding when the embedding is loaded.
    """
    path = str(path)
    config_file, action_file = fs.join(path, CONFIG), fs.join(path, ACTION_TOKENIZER)
    if not fs.isfile(config_file):
        raise CheckpointError(f"{path}: not a Hugging Face PaliGemma directory (no {CONFIG})")
    try:
        d = json.loads(fs.read_text(config_file))
    except json.JSONDecodeError as e:
        raise CheckpointError(f"{config_file}: not valid JSON: {e}") from e
    action = None
    if fs.isfile(action_file):
        action = BinActionTokenizer.from_dict(json.loads(fs.read_text(action_file)))
    config = config_from_hf(d, source=config_file, num_action_tokens=action.num_bins if action else 0)
    if action is not None and action.first_token_id != config.vocab.first_action_id:
        raise CheckpointError(
            f"{action_file}: first_token_id {action.first_token_id} does not follow <image> = "
            f"{config.vocab.image_token_id} ({CONFIG} image_token_index)"
        )
    tensors: dict[str, LazyTensor] = {}
    heads: list[tuple[str, LazyTensor]] = []
    for file in _shard_files(path):
        short = file.rpartition("/")[2]
        try:
            stored = _remote_tensors(file) if fs.is_remote(file) else _local_tensors(file)
        except CheckpointError:
            raise
        except Exception as e:  # safetensors raises its own error types for truncated or foreign files
            raise CheckpointError(f"{file}: not a readable safetensors file: {e}") from e
        for name, tensor in stored.items():
            canonical = mapping.canonical_hf_name(name)
            if canonical in mapping.HF_TIED_HEADS:
                heads.append((f"{short}:{name}", tensor))
            elif canonical in tensors:
                raise CheckpointError(f"{path}: tensor {canonical} is stored twice (as {name} in {short})")
            else:
                tensors[canonical] = tensor
    if heads and mapping.HF_EMBEDDING in tensors:
        tensors[mapping.HF_EMBEDDING] = _checked_tied(tensors[mapping.HF_EMBEDDING], heads, path)
    return HFDirectory(Path(path) if not fs.is_remote(path) else path, tensors, config, action)


def _checked_tied(embedding: LazyTensor, heads: list[tuple[str, LazyTensor]], path: str) -> LazyTensor:
    def load() -> np.ndarray:
        table = embedding.load()
        for where, head in heads:
            if head.shape != embedding.shape or not np.array_equal(head.load(), table):
                raise CheckpointError(
                    f"{path}: output head {where} {head.shape} differs from the embedding {embedding.shape}; "
                    "PaliGemma ties them and cast_jax cannot represent an untied head"
                )
        return table

    return LazyTensor(embedding.shape, embedding.dtype, load)


# ----------------------------------------------------------------------------------------------- write


def write_hf_dir(
    tensors: Mapping[str, LazyTensor],
    config: PaliGemmaConfig,
    dst: str | Path,
    *,
    dtype: str | None = None,
    tokenizer: str | Path | None = None,
    action_tokenizer: BinActionTokenizer | None = None,
    max_shard_bytes: int = DEFAULT_MAX_SHARD_BYTES,
    progress: bool = False,
) -> Path:
    """Writes our tensors (paths of our tree) as an HF PaliGemma directory.

    Holds one of our tensors and one shard in memory at a time. A model with action tokens needs
    `action_tokenizer` (its bins must be the layout's action tokens); `tokenizer`, a sentencepiece model,
    adds HF tokenizer files with <image> and the action tokens.
    """
    layout = config.vocab
    if layout.num_action_tokens and action_tokenizer is None:
        raise CheckpointError(f"{dst}: a model with {layout.num_action_tokens} action tokens needs its action "
                              "tokenizer (bins, range, horizon, action dims) to be exported")
    if action_tokenizer is not None and (action_tokenizer.num_bins, action_tokenizer.first_token_id) != (
        layout.num_action_tokens, layout.first_action_id
    ):
        raise CheckpointError(
            f"action tokenizer ({action_tokenizer.num_bins} bins from id {action_tokenizer.first_token_id}) does "
            f"not match the vocabulary ({layout.num_action_tokens} action tokens from id {layout.first_action_id})"
        )
    dst = Path(dst)
    dst.mkdir(parents=True, exist_ok=True)
    plan = mapping.hf_plan(tensors)
    out_dtype = np.dtype(dtype) if dtype is not None else None
    itemsize = lambda dt: (out_dtype or dt).itemsize
    shards: list[list[str]] = [[]]
    size = 0
    for name, shape, dt in plan:
        nbytes = int(np.prod(shape, dtype=np.int64)) * itemsize(dt)
        if shards[-1] and size + nbytes > max_shard_bytes:
            shards.append([])
            size = 0
        shards[-1].append(name)
        size += nbytes
    total = sum(int(np.prod(s, dtype=np.int64)) * itemsize(dt) for _, s, dt in plan)
    names = [SINGLE] if len(shards) == 1 else [
        f"model-{i + 1:05d}-of-{len(shards):05d}.safetensors" for i in range(len(shards))]
    shard_of = {n: names[i] for i, shard in enumerate(shards) for n in shard}
    for stale in [dst / SINGLE, dst / INDEX, *dst.glob("model-*-of-*.safetensors")]:
        stale.unlink(missing_ok=True)

    stored_dtype = str(out_dtype or plan[0][2])
    buffer: dict[str, np.ndarray] = {}
    shard = 0
    bar = tqdm(total=len(plan), desc=f"writing {dst.name}", unit="tensor", disable=not progress)
    for name, array in mapping.iter_to_hf(tensors):
        buffer[name] = array.astype(out_dtype) if out_dtype is not None else array
        bar.update()
        if len(buffer) == len(shards[shard]):
            save_file(buffer, dst / names[shard], metadata={"format": "pt"})
            buffer, shard = {}, shard + 1
    bar.close()
    if len(shards) > 1:
        index = {"metadata": {"total_size": total}, "weight_map": shard_of}
        (dst / INDEX).write_text(json.dumps(index, indent=2) + "\n")
    (dst / CONFIG).write_text(json.dumps(config_to_hf(config, stored_dtype), indent=2) + "\n")
    (dst / "generation_config.json").write_text(
        json.dumps({"bos_token_id": 2, "eos_token_id": 1, "pad_token_id": 0}, indent=2) + "\n")
    if action_tokenizer is not None:
        action_tokenizer.save(dst / ACTION_TOKENIZER)
    else:
        (dst / ACTION_TOKENIZER).unlink(missing_ok=True)
    if tokenizer is not None:
        write_tokenizer(tokenizer, layout, dst)
        write_processor(config, dst)  # a processor needs the tokenizer files
    return dst
