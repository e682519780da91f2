"""The one table between cast_jax's parameter tree (big_vision layout) and Hugging Face PaliGemma names.

Every entry pairs a path of our tree with the Hugging Face tensor(s) it becomes, and the reshape between
them. Stacked (scanned) parameters carry a leading depth axis L and map to one HF tensor per layer ("{i}"
in the name); fused parameters carry a slot axis after it (qkv: 3, kv: 2, gate/up: 2) and map to one HF
tensor per slot. The reshapes keep the head axis N and the head dimension H apart from the width D, so they
hold when N * H != D and for any number of kv heads K (the official converter's do not).

HF names are written in the layout of the published PaliGemma checkpoints (``vision_tower.vision_model.*``,
``multi_modal_projector.*``, ``language_model.model.*``; the output head is tied and not stored), which
every transformers version loads; `canonical_hf_name` also accepts the layout of transformers 5 in memory.
"""

from __future__ import annotations

import dataclasses
import re
from collections.abc import Callable, Iterator, Mapping

import jax
import numpy as np

from cast_jax.weights.errors import CheckpointError
from cast_jax.weights.tree import LazyTensor, Shape

Array = np.ndarray


@dataclasses.dataclass(frozen=True)
class Transform:
    """`to_hf`: one layer/slot of ours -> the HF tensor; `from_hf`: HF tensor, our layer/slot shape -> ours."""

    to_hf: Callable[[Array], Array]
    from_hf: Callable[[Array, Shape], Array]


_reshaped = lambda w, shape: w.reshape(shape)
_transposed = lambda w, shape: w.T.reshape(shape)

SAME = Transform(lambda x: x, _reshaped)
FLAT = Transform(lambda x: x.reshape(-1), _reshaped)  # attention bias [N, H] <-> [N*H]
POS_EMBEDDING = Transform(lambda x: x.reshape(x.shape[-2:]), _reshaped)  # [1, P, W] <-> [P, W]
CONV = Transform(lambda x: x.transpose(3, 2, 0, 1), lambda w, shape: w.transpose(2, 3, 1, 0))  # HWIO <-> OIHW
# Dense kernel [in, *out] <-> torch Linear weight [prod(out), in]  (SigLIP q/k/v [W, N, H], MLPs, projector).
DENSE = Transform(lambda x: x.reshape(x.shape[0], -1).T, _transposed)
# Dense kernel [*in, out] <-> [out, prod(in)]  (SigLIP out [N, H, W], Gemma attn_vec_einsum [N, H, D]).
DENSE_OUT = Transform(lambda x: x.reshape(-1, x.shape[-1]).T, _transposed)
# Gemma q/k/v einsum weight [heads, D, H] <-> [heads*H, D]: the head axis stays outermost in HF's rows.
HEADS = Transform(
    lambda x: x.transpose(0, 2, 1).reshape(-1, x.shape[1]),
    lambda w, shape: w.reshape(shape[0], shape[2], shape[1]).transpose(0, 2, 1),
)


@dataclasses.dataclass(frozen=True)
class Rule:
    """`ours` <-> `hf` (one name per slot; "{i}" marks a stacked parameter, one HF tensor per layer)."""

    ours: str
    hf: tuple[str, ...]
    transform: Transform

    @property
    def stacked(self) -> bool:
        return "{i}" in self.hf[0]

    @property
    def slotted(self) -> bool:
        return len(self.hf) > 1


_V = "vision_tower.vision_model."
_VL = _V + "encoder.layers.{i}."
_ENC = "img/Transformer/encoderblock/"
_MHA = _ENC + "MultiHeadDotProductAttention_0/"
_T = "language_model.model."
_TL = _T + "layers.{i}."
_PROJ = "multi_modal_projector.linear."


def _rule(ours: str, hf: str | tuple[str, ...], transform: Transform = SAME) -> Rule:
    return Rule(ours, (hf,) if isinstance(hf, str) else hf, transform)


RULES: tuple[Rule, ...] = (
    # SigLIP.
    _rule("img/embedding/kernel", _V + "embeddings.patch_embedding.weight", CONV),
    _rule("img/embedding/bias", _V + "embeddings.patch_embedding.bias"),
    _rule("img/pos_embedding", _V + "embeddings.position_embedding.weight", POS_EMBEDDING),
    _rule(_ENC + "LayerNorm_0/scale", _VL + "layer_norm1.weight"),
    _rule(_ENC + "LayerNorm_0/bias", _VL + "layer_norm1.bias"),
    *(
        r
        for ours, hf in (("query", "q_proj"), ("key", "k_proj"), ("value", "v_proj"))
        for r in (
            _rule(_MHA + f"{ours}/kernel", _VL + f"self_attn.{hf}.weight", DENSE),
            _rule(_MHA + f"{ours}/bias", _VL + f"self_attn.{hf}.bias", FLAT),
        )
    ),
    _rule(_MHA + "out/kernel", _VL + "self_attn.out_proj.weight", DENSE_OUT),
    _rule(_MHA + "out/bias", _VL + "self_attn.out_proj.bias"),
    _rule(_ENC + "LayerNorm_1/scale", _VL + "layer_norm2.weight"),
    _rule(_ENC + "LayerNorm_1/bias", _VL + "layer_norm2.bias"),
    _rule(_ENC + "MlpBlock_0/Dense_0/kernel", _VL + "mlp.fc1.weight", DENSE),
    _rule(_ENC + "MlpBlock_0/Dense_0/bias", _VL + "mlp.fc1.bias"),
    _rule(_ENC + "MlpBlock_0/Dense_1/kernel", _VL + "mlp.fc2.weight", DENSE),
    _rule(_ENC + "MlpBlock_0/Dense_1/bias", _VL + "mlp.fc2.bias"),
    _rule("img/Transformer/encoder_norm/scale", _V + "post_layernorm.weight"),
    _rule("img/Transformer/encoder_norm/bias", _V + "post_layernorm.bias"),
    # Projector (big_vision keeps it as the ViT's head).
    _rule("img/head/kernel", _PROJ + "weight", DENSE),
    _rule("img/head/bias", _PROJ + "bias"),
    # Gemma.
    _rule("llm/embedder/input_embedding", _T + "embed_tokens.weight"),
    _rule("llm/layers/pre_attention_norm/scale", _TL + "input_layernorm.weight"),
    _rule("llm/layers/attn/q_einsum/w", _TL + "self_attn.q_proj.weight", HEADS),
    _rule("llm/layers/attn/kv_einsum/w", (_TL + "self_attn.k_proj.weight", _TL + "self_attn.v_proj.weight"), HEADS),
    _rule(
        "llm/layers/attn/qkv_einsum/w",
        (_TL + "self_attn.q_proj.weight", _TL + "self_attn.k_proj.weight", _TL + "self_attn.v_proj.weight"),
        HEADS,
    ),
    _rule("llm/layers/attn/attn_vec_einsum/w", _TL + "self_attn.o_proj.weight", DENSE_OUT),
    _rule("llm/layers/pre_ffw_norm/scale", _TL + "post_attention_layernorm.weight"),
    _rule("llm/layers/mlp/gating_einsum", (_TL + "mlp.gate_proj.weight", _TL + "mlp.up_proj.weight"), DENSE),
    _rule("llm/layers/mlp/linear", _TL + "mlp.down_proj.weight", DENSE),
    _rule("llm/final_norm/scale", _T + "norm.weight"),
)
EMBEDDING = "llm/embedder/input_embedding"
HF_EMBEDDING = _T + "embed_tokens.weight"
# Names of the tied output head, accepted on reading when equal to the embedding; never written.
HF_TIED_HEADS = ("lm_head.weight", "language_model.lm_head.weight")

_BY_PATH = {r.ours: r for r in RULES}

# Other spellings of the same tensors -> the names above (transformers 5 in memory, and SigLIP without
# its `vision_model` level as transformers 5 saves it).
_ALIASES: tuple[tuple[re.Pattern[str], str], ...] = (
    (re.compile(r"^model\.language_model\.(?!model\.)"), "language_model.model."),
    (re.compile(r"^model\.vision_tower\.(?!vision_model\.)"), "vision_tower.vision_model."),
    (re.compile(r"^model\.(vision_tower|multi_modal_projector)\."), r"\1."),
    (re.compile(r"^vision_tower\.(?!vision_model\.)"), "vision_tower.vision_model."),
)


def canonical_hf_name(name: str) -> str:
    for pattern, replacement in _ALIASES:
        name = pattern.sub(replacement, name)
    return name


def rules_for(paths: object) -> list[Rule]:
    """The rules for the given paths of our tree, in table order; every path must have one."""
    paths = set(paths)  # type: ignore[arg-type]
    unknown = sorted(paths - set(_BY_PATH))
    if unknown:
        raise CheckpointError(f"no Hugging Face mapping for parameter(s) {unknown}")
    return [r for r in RULES if r.ours in paths]


def _units(rule: Rule, shape: Shape) -> Iterator[tuple[str, tuple[int, ...], Shape]]:
    """(HF name, index into our array, shape of that layer/slot) for every HF tensor of one rule."""
    depth = shape[0] if rule.stacked else None
    unit_shape = shape[(1 if rule.stacked else 0) + (1 if rule.slotted else 0):]
    if rule.slotted and shape[int(rule.stacked)] != len(rule.hf):
        raise CheckpointError(f"{rule.ours}: expected {len(rule.hf)} slots on axis {int(rule.stacked)}, got {shape}")
    for i in range(depth) if depth is not None else [None]:
        for s, name in enumerate(rule.hf):
            index = ((i,) if i is not None else ()) + ((s,) if rule.slotted else ())
            yield (name.format(i=i) if i is not None else name), index, unit_shape


def hf_shapes(shapes: Mapping[str, Shape]) -> dict[str, Shape]:
    """Our path -> shape  =>  HF name -> shape (computed abstractly)."""
    out: dict[str, Shape] = {}
    for rule in rules_for(shapes):
        for name, _, unit_shape in _units(rule, shapes[rule.ours]):
            spec = jax.ShapeDtypeStruct(unit_shape, np.float32)
            out[name] = tuple(jax.eval_shape(rule.transform.to_hf, spec).shape)
    return out


def iter_to_hf(tensors: Mapping[str, LazyTensor]) -> Iterator[tuple[str, Array]]:
    """Our tensors -> (HF name, array) pairs in table order, loading one of ours at a time."""
    for rule in rules_for(tensors):
        array = tensors[rule.ours].load()
        for name, index, _ in _units(rule, array.shape):
            yield name, np.ascontiguousarray(rule.transform.to_hf(array[index]))
        del array


def hf_plan(tensors: Mapping[str, LazyTensor]) -> list[tuple[str, Shape, np.dtype]]:
    """(HF name, shape, dtype) of what `iter_to_hf` will yield, in the same order, without loading anything."""
    shapes = hf_shapes({k: t.shape for k, t in tensors.items()})
    return [(name, shapes[name], tensors[rule.ours].dtype)
            for rule in rules_for(tensors) for name, _, _ in _units(rule, tensors[rule.ours].shape)]


def from_hf(hf: Mapping[str, LazyTensor], shapes: Mapping[str, Shape]) -> dict[str, LazyTensor]:
    """HF tensors (canonical names, shapes already checked) -> our tensors of `shapes`, loaded on demand.

    A stacked parameter is assembled layer by layer into one preallocated array, so reading it never holds
    more than that array plus one HF tensor.
    """
    out: dict[str, LazyTensor] = {}
    for rule in rules_for(shapes):
        shape = tuple(shapes[rule.ours])
        units = list(_units(rule, shape))
        dtype = hf[units[0][0]].dtype

        def load(rule=rule, shape=shape, units=units, dtype=dtype) -> Array:
            array = np.empty(shape, dtype)
            for name, index, unit_shape in units:
                array[index] = rule.transform.from_hf(hf[name].load(), unit_shape)
            return array

        out[rule.ours] = LazyTensor(shape, np.dtype(dtype), load)
    return out
