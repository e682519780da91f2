"""The PaliGemma VLA task: action chunks as bin tokens after an instruction prompt (prefix-LM).

Loss: next-token cross-entropy on the suffix (H * D action tokens + EOS), with the vocabulary projection
run only at those positions. Metrics: token accuracy, teacher-forced decoded-action L1 (normalized and in
metres). Evaluation decodes greedily (constrained to action tokens, as the policy does) and probes
steerability: how much the decoded chunk changes when the batch's instructions are permuted, per branch
and per dataset. It also measures how much the model uses its inputs (`uses/image`, `uses/instruction`):
the rise of the teacher-forced loss, in nats per target token, when each example gets another example's
image or instruction. A model that reads neither scores ~0 on both, however low its loss.

Config fields used (see configs/nav.py): model.*, actions.*, tokenizer.*, max_prefix_len, data.*,
init_from, cache_dir, batch_size, eval.batch_size, seed.
"""

from __future__ import annotations

import dataclasses
import functools
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import optax
from etils import epath

from cast_jax import fs
from cast_jax.data.batches import TokenizerSpec, VLABatch, with_prompts_of
from cast_jax.data.normalization import ActionNormalization, maps_from_json, maps_to_json
from cast_jax.data.schema import BRANCH_NAMES
from cast_jax.errors import ConfigError
from cast_jax.models.paligemma import PaliGemma, PaliGemmaConfig, get_config
from cast_jax.models.paligemma import init_params as init_paligemma
from cast_jax.policies import vla as vla_policy
from cast_jax.tasks import synthetic
from cast_jax.tasks.base import DataStream, Metrics, Params, SumCount
from cast_jax.tasks.token_loss import token_cross_entropy
from cast_jax.tokenizers import BinActionTokenizer, TextTokenizer, VocabLayout
from cast_jax.tokenizers.training import cached_sentencepiece

DEMO_HINT = "To see the whole system work without weights or data, run `python -m cast_jax.demo`."


def build_model_config(model: ml_collections.ConfigDict, vocab: VocabLayout) -> PaliGemmaConfig:
    """A named PaliGemma size with `model.vision` / `model.text` field overrides (tiny test models)."""
    base = get_config(model.variant, dtype=model.dtype, param_dtype=model.param_dtype,
                      remat_policy=model.remat_policy)
    try:
        vision = dataclasses.replace(base.vision, **model.vision.to_dict())
        text = dataclasses.replace(base.text, **model.text.to_dict())
    except TypeError as e:
        raise ConfigError(f"config.model.vision / config.model.text: {e}") from e
    return dataclasses.replace(base, vision=vision, text=text, vocab=vocab)


class VLATask:
    """PaliGemma + bin action tokens. Holds the tokenizers and normalization (real state), hence a class."""

    def __init__(self, config: ml_collections.ConfigDict, metadata: dict[str, Any] | None = None):
        self.config = config
        self.resumed = metadata is not None
        if metadata is None:
            self._tokenizer_bytes = self._trained_tokenizer() if config.tokenizer.train_vocab_size else None
            base_size = config.model.vocab_base_size or self.text_tokenizer.vocab_size
            vocab = VocabLayout(base_size=base_size, num_action_tokens=config.actions.num_bins)
            self.model_config = build_model_config(config.model, vocab)
            a = config.actions
            self.action_tokenizer = BinActionTokenizer(num_bins=a.num_bins, horizon=a.horizon, action_dim=a.dim,
                                                       first_token_id=vocab.first_action_id, low=a.low, high=a.high,
                                                       order=a.order)
            self.max_prefix_len = config.max_prefix_len
            # The synthetic stream's (identity) maps until train_stream has built the pipeline's.
            self.normalizations: dict[str, ActionNormalization] = synthetic.normalizations()
            self.metres_per_unit = synthetic.METRES_PER_UNIT if config.data.source == "synthetic" \
                else config.data.metres_per_unit
            self.statistics = None  # the pipeline's, once train_stream has built it
        else:
            spec = TokenizerSpec.from_metadata(metadata["tokenizer"])
            self._tokenizer_bytes = spec.model_bytes()
            self.model_config = PaliGemmaConfig.from_dict(metadata["model"])
            self.action_tokenizer = spec.action
            self.max_prefix_len = spec.max_prefix_len
            self.normalizations = maps_from_json(metadata["action_normalization"])
            self.metres_per_unit = float(metadata["metres_per_unit"])
            self.statistics = metadata.get("statistics")
        self.model = PaliGemma(self.model_config)
        self.suffix_len = self.action_tokenizer.num_tokens + 1  # action tokens + EOS

    # -- construction helpers -------------------------------------------------------------------------------

    def check_ready(self) -> None:
        """Fails at once, before any compute, when training lacks its inputs (weights, tokenizer, data)."""
        c = self.config
        missing = []
        if c.model.pretrained and not c.init_from and not self.resumed:
            missing.append("--config.init_from=/path/to/paligemma-3b-pt-224.npz (big_vision) or an HF directory")
        if not c.tokenizer.path and not c.tokenizer.train_vocab_size:
            missing.append("--config.tokenizer.path=/path/to/paligemma_tokenizer.model")
        if c.data.source == "rlds" and not c.data.data_dir:
            missing.append("--config.data.data_dir=/path/to/tensorflow_datasets (built with `tfds build`)")
        if missing:
            raise ConfigError("this config needs:\n  " + "\n  ".join(missing) + f"\n{DEMO_HINT}")
        if c.data.source not in ("synthetic", "rlds"):
            raise ConfigError(f"config.data.source={c.data.source!r}: expected 'synthetic' or 'rlds'")
        # Remote inputs (gs://...) are reached here, before any compute: a missing object or a bucket without
        # permission fails now, naming the path, not after the model is built.
        if c.init_from and not self.resumed:
            from cast_jax.weights import detect_format

            if detect_format(c.init_from) == "big_vision":
                fs.check_file(c.init_from, "config.init_from")
        if c.data.source == "rlds":
            fs.check_dir(c.data.data_dir, "config.data.data_dir")
        self.text_tokenizer  # noqa: B018  (loads and checks the tokenizer file)

    def _trained_tokenizer(self) -> bytes:
        """A small sentencepiece model trained on the instructions, cached by corpus and size."""
        corpus_file = self.config.tokenizer.train_corpus
        if corpus_file:
            path = Path(corpus_file).expanduser()
            if not path.is_file():
                raise ConfigError(f"config.tokenizer.train_corpus={corpus_file!r}: no such file")
            corpus = [line for line in path.read_text().splitlines() if line.strip()]
        else:
            corpus = list(synthetic.INSTRUCTIONS) * 20
        return cached_sentencepiece(corpus, self.config.tokenizer.train_vocab_size, self.config.cache_dir)

    @functools.cached_property
    def text_tokenizer(self) -> TextTokenizer:
        """The sentencepiece tokenizer, loaded on first use (a dry run never needs the file)."""
        if self._tokenizer_bytes is None:
            path = self.config.tokenizer.path  # local or remote (gs://...)
            if not fs.is_remote(path) and not Path(path).expanduser().is_file():
                raise ConfigError(f"config.tokenizer.path={path!r}: no such file. {DEMO_HINT}")
            fs.check_file(path, "config.tokenizer.path")
            self._tokenizer_bytes = fs.read_bytes(path)
        tokenizer = TextTokenizer(self._tokenizer_bytes)
        base = getattr(self, "model_config", None)
        if base is not None and tokenizer.vocab_size != base.vocab.base_size:
            raise ConfigError(f"tokenizer has {tokenizer.vocab_size} pieces but the model's base vocabulary has "
                              f"{base.vocab.base_size} rows (config.model.vocab_base_size)")
        return tokenizer

    def tokenizer_spec(self) -> TokenizerSpec:
        """The token layout of training and serving (stored in the checkpoint with the model embedded)."""
        self.text_tokenizer  # noqa: B018  (loads and checks the tokenizer bytes)
        return TokenizerSpec(self._tokenizer_bytes, self.action_tokenizer, self.max_prefix_len)

    # -- Task protocol --------------------------------------------------------------------------------------

    def metadata(self) -> dict[str, Any]:
        return {
            "policy": vla_policy.KIND,
            "model": self.model_config.to_dict(),
            "tokenizer": self.tokenizer_spec().to_metadata(),
            "action_normalization": maps_to_json(self.normalizations),
            "metres_per_unit": self.metres_per_unit,
            "decoding": self.config.actions.decoding,
            "statistics": self.statistics,
        }

    def _stream(self, split: str, batch_size: int, seed: int, process_index: int, process_count: int,
                train: bool) -> DataStream:
        if self.config.data.source == "synthetic":
            return synthetic.SyntheticVLAStream(
                self.tokenizer_spec(), batch_size=batch_size, image_size=self.model_config.vision.image_size,
                seed=seed, process_index=process_index, process_count=process_count)
        from cast_jax.data.pipeline import DataPipeline
        from cast_jax.tasks import pipeline_stream

        c = self.config
        pipeline_config = pipeline_stream.vla_pipeline_config(
            c, split=split, batch_size=batch_size // process_count, image_size=self.model_config.vision.image_size,
            horizon=self.action_tokenizer.horizon)
        # Held-out batches are drawn like training ones (the mixture, every branch) but from a fixed seed and
        # without augmentation, so every evaluation sees the same batches; an ordered pass would show one
        # source only within the first few batches.
        pipeline = DataPipeline(pipeline_config, tokenizer=self.tokenizer_spec(), process_index=process_index,
                                process_count=process_count, train=True,
                                statistics=(self.statistics or {}).get("groups"))
        if train:
            self.statistics = pipeline.statistics_json()
            self.normalizations = pipeline.normalizations()
        state_dir = str(epath.Path(c.workdir) / "data_state") if train else None
        return pipeline_stream.PipelineStream(pipeline, state_dir, keep=c.checkpoint.keep)

    def train_stream(self, process_index: int, process_count: int) -> DataStream:
        self.check_ready()
        return self._stream(self.config.data.train_split, self.config.batch_size, self.config.seed, process_index,
                            process_count, train=True)

    def eval_stream(self, process_index: int, process_count: int) -> DataStream | None:
        return self._stream(self.config.data.eval_split, self.config.eval.batch_size, self.config.seed + 1_000_003,
                            process_index, process_count, train=False)

    def init_params(self, rng: jax.Array) -> Params:
        return init_paligemma(self.model_config, rng)

    def load_pretrained(self, params: Params) -> Params:
        """Weights from a big_vision .npz or an HF directory, checked strictly against the model config (every
        key, every shape); new action-token rows are initialized from the pretrained rows' statistics. Each
        host reads the file and places only its own shards."""
        if not self.config.init_from:
            return params
        from cast_jax.weights import load_params

        loaded, checkpoint = load_params(self.config.init_from, self.model_config)
        for note in checkpoint.notes:
            print(f"init_from {self.config.init_from}: {note}", flush=True)

        def place(current: jax.Array, value: np.ndarray) -> jax.Array:
            value = np.asarray(value, current.dtype)
            return jax.make_array_from_callback(current.shape, current.sharding, lambda index: value[index])

        return jax.tree.map(place, params, loaded)

    def tokens_per_example(self) -> int:
        return self.model_config.vision.num_patches + self.max_prefix_len + self.suffix_len

    def loss(self, params: Params, batch: VLABatch, rng: jax.Array) -> tuple[jax.Array, Metrics]:
        del rng  # no dropout
        logits, targets, weights = self._suffix_logits(params, batch)
        a = self.action_tokenizer
        nll = token_cross_entropy(logits, targets, a.first_token_id, a.num_bins, self.config.actions.bin_smoothing)
        total = jnp.maximum(weights.sum(), 1.0)
        loss = (nll * weights).sum() / total
        predicted = jnp.argmax(logits, axis=-1)
        accuracy = ((predicted == targets) * weights).sum() / total
        errors = self._action_errors(predicted[:, :-1], batch)
        return loss, {"token_accuracy": accuracy, **{k: s / jnp.maximum(c, 1.0) for k, (s, c) in errors.items()}}

    def evaluate(self, params: Params, batch: VLABatch, rng: jax.Array) -> dict[str, SumCount]:
        del rng  # deterministic decoding (config.actions.decoding)
        prompt = self.prompt_only(batch)
        tokens = self._generate(params, prompt)
        out = {f"decoded_{k}": v for k, v in self._action_errors(tokens, batch).items()}
        # Steerability probe: every example gets the next example's instruction (a cyclic shift).
        order = jnp.roll(jnp.arange(batch.tokens.shape[0]), 1)
        shifted = dataclasses.replace(prompt, tokens=prompt.tokens[order], input_mask=prompt.input_mask[order])
        changed = jnp.any((shifted.tokens != prompt.tokens) & (prompt.input_mask | shifted.input_mask), axis=1)
        other = self._generate(params, shifted)
        a, _ = self.action_tokenizer.decode(tokens)
        b, _ = self.action_tokenizer.decode(other)
        delta = jnp.nan_to_num(jnp.abs(a - b), nan=0.0).mean(axis=(1, 2))  # [B] normalized units
        weight = changed.astype(jnp.float32)
        out["steer/all"] = ((delta * weight).sum(), weight.sum())
        # Input dependence: each example with the same shift's image, and with its prompt (teacher-forced).
        own = self._token_nll(params, batch)
        other_image = dataclasses.replace(batch, image=batch.image[order],
                                          image_mask=None if batch.image_mask is None else batch.image_mask[order])
        image_differs = jnp.any(other_image.image != batch.image, axis=tuple(range(1, batch.image.ndim)))
        image_weight = image_differs.astype(jnp.float32)
        out["uses/image"] = (((self._token_nll(params, other_image) - own) * image_weight).sum(), image_weight.sum())
        rise = self._token_nll(params, with_prompts_of(batch, order)) - own
        out["uses/instruction"] = ((rise * weight).sum(), weight.sum())
        for i, name in enumerate(BRANCH_NAMES):
            w = weight * (batch.branch_id == i)
            out[f"steer/branch/{name}"] = ((delta * w).sum(), w.sum())
        for i, name in enumerate(self.normalizations):
            w = weight * (batch.dataset_id == i)
            out[f"steer/dataset/{name}"] = ((delta * w).sum(), w.sum())
        return out

    def make_policy(self, params: Params) -> vla_policy.VLAPolicy:
        return vla_policy.VLAPolicy.from_metadata(self.metadata(), params)

    # -- pieces ---------------------------------------------------------------------------------------------

    def _suffix_logits(self, params: Params, batch: VLABatch) -> tuple[jax.Array, jax.Array, jax.Array]:
        """Logits [B, M, V] at the M = H*D + 1 positions that predict the suffix, targets int [B, M],
        weights float [B, M] (the loss mask at the targets)."""
        start = jnp.argmax(batch.loss_mask, axis=1)  # first suffix token
        positions = start[:, None] - 1 + jnp.arange(self.suffix_len)[None]
        logits = self.model.apply({"params": params}, batch.image, batch.tokens, batch.input_mask,
                                  batch.mask_ar, logits_positions=positions)
        targets = jnp.take_along_axis(batch.tokens, positions + 1, axis=1)
        weights = jnp.take_along_axis(batch.loss_mask, positions + 1, axis=1).astype(jnp.float32)
        return logits, targets, weights

    def _token_nll(self, params: Params, batch: VLABatch) -> jax.Array:
        """Teacher-forced cross-entropy per example [B]: the mean over its target tokens."""
        logits, targets, weights = self._suffix_logits(params, batch)
        nll = optax.softmax_cross_entropy_with_integer_labels(logits, targets)
        return (nll * weights).sum(axis=1) / jnp.maximum(weights.sum(axis=1), 1.0)

    def _action_errors(self, tokens: jax.Array, batch: VLABatch) -> dict[str, SumCount]:
        """Action tokens [B, H*D] vs batch.actions [B, H, D]: mean |error| of the normalized values, mean
        per-step euclidean error in metres, and the fraction of valid (action-bin) tokens, as (sum, count).
        Masked steps and invalid tokens count as neither error nor weight."""
        predicted, valid = self.action_tokenizer.decode(tokens)
        mask = valid & batch.action_mask[..., None].astype(bool)
        diff = jnp.where(mask, predicted - batch.actions, 0.0)
        scales = jnp.asarray(np.stack([m.scale for m in self.normalizations.values()]))  # [num_datasets, D]
        metres = jnp.linalg.norm(diff * scales[batch.dataset_id][:, None] * self.metres_per_unit, axis=-1)  # [B, H]
        step_mask = jnp.all(mask, axis=-1).astype(jnp.float32)
        f32 = lambda x: jnp.asarray(x, jnp.float32)
        return {"action_l1": (jnp.abs(diff).sum(), f32(mask.sum())),
                "action_l1_m": ((metres * step_mask).sum(), step_mask.sum()),
                "action_valid": (f32(valid.sum()), f32(valid.size))}

    @staticmethod
    def prompt_only(batch: VLABatch) -> VLABatch:
        """The prefix of a training batch as an inference prompt (suffix turned into padding)."""
        keep = batch.input_mask.astype(bool) & ~batch.mask_ar.astype(bool)
        return VLABatch(image=batch.image, tokens=jnp.where(keep, batch.tokens, 0), input_mask=keep,
                        mask_ar=jnp.zeros_like(keep), loss_mask=jnp.zeros_like(keep))

    def _generate(self, params: Params, prompt: VLABatch) -> jax.Array:
        """Action tokens int32 [B, H*D], decoded as the policy decodes them."""
        return vla_policy.action_tokens(self.model, params, prompt, self.action_tokenizer,
                                        self.config.actions.decoding)
