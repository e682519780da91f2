"""PaliGemma on the `bench` config (shared/BENCH.md): training step and action-chunk decoding, cast_jax vs
Hugging Face transformers on torch's CPU build, on the same machine in one run.

    python benchmarks/bench_paligemma.py [--steps=5] [--skip_torch]

Like the entry points, it restarts itself with huge pages for large allocations (cast_jax/hugepages.py; both
frameworks in the run get them); CAST_JAX_HUGEPAGES=0 measures without. The training step donates its state, as
the trainer's does (torch's AdamW updates in place too).

Prints one table: training step time (forward + backward + AdamW) and achieved FLOP/s as a fraction of a jitted
2048x2048 float32 matmul measured in the same run, then the latency of decoding a 16-token action chunk with and
without the KV cache, and transformers' generate on the same config. FLOPs per step come from XLA's cost analysis
of the cast_jax step (the same model math as the torch step, except where noted).
"""

from __future__ import annotations

import argparse
import functools
import os
import statistics
import time
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np
import optax

from cast_jax import hugepages
from cast_jax.models import decode
from cast_jax.models import paligemma as pg
from cast_jax.models.gemma import GemmaConfig
from cast_jax.models.siglip import SigLIPConfig
from cast_jax.tokenizers.vocab import VocabLayout

BATCH, PREFIX, SUFFIX, NEW_TOKENS = 8, 24, 17, 16
BENCH = pg.PaliGemmaConfig(
    vision=SigLIPConfig(image_size=224, patch_size=14, width=384, depth=4, mlp_dim=1536, num_heads=6),
    text=GemmaConfig(width=512, depth=4, mlp_dim=2048, num_heads=8, num_kv_heads=1, head_dim=64),
    vocab=VocabLayout(num_action_tokens=128),
)


def timed(fn: Callable[[], object], repeats: int) -> float:
    """Median wall time of `fn()` (which must block until done) after one warm-up call."""
    fn()
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def matmul_flops_per_s(repeats: int = 10) -> float:
    a = jnp.ones((2048, 2048), jnp.float32)
    f = jax.jit(lambda x: x @ x)
    return 2 * 2048**3 / timed(lambda: f(a).block_until_ready(), repeats)


def forward_flops(config: pg.PaliGemmaConfig, batch: int, text_len: int, logit_rows: int) -> float:
    """Model FLOPs of one forward pass (2 per multiply-add of every matmul, attention included), for `batch`
    images with `text_len` text tokens each, projecting `logit_rows` rows per example onto the vocabulary.

    Counted by hand because XLA's cost analysis counts a while loop's body once: the scanned layers would be
    counted as one layer each (the figure this script printed before was about half the real one).
    """
    v, t = config.vision, config.text
    n = v.num_patches
    vision = n * v.patch_size**2 * 3 * v.width + v.depth * (n * (4 * v.width**2 + 2 * v.width * v.mlp_dim)
                                                            + 2 * n * n * v.width)
    seq = n + text_len
    qkvo = t.width * t.head_dim * (2 * t.num_heads + 2 * t.num_kv_heads)
    text = t.depth * (seq * (qkvo + 3 * t.width * t.mlp_dim) + 2 * seq * seq * t.num_heads * t.head_dim)
    projector = n * v.width * t.width
    logits = logit_rows * t.width * config.vocab_size
    return 2.0 * batch * (vision + projector + text + logits)


def make_batch(rng: np.random.Generator):
    image = rng.integers(0, 256, (BATCH, 224, 224, 3), dtype=np.uint8)
    first = BENCH.vocab.first_action_id
    prefix = np.concatenate([np.full((BATCH, 1), 2), rng.integers(3, 256_000, (BATCH, PREFIX - 2)),
                             np.full((BATCH, 1), 108)], axis=1)
    suffix = np.concatenate([rng.integers(first, first + 128, (BATCH, SUFFIX - 1)), np.ones((BATCH, 1))], axis=1)
    tokens = np.concatenate([prefix, suffix], axis=1).astype(np.int32)
    mask_ar = np.arange(PREFIX + SUFFIX)[None].repeat(BATCH, 0) >= PREFIX
    return image, tokens, mask_ar


def jax_train_step(image, tokens, mask_ar, target_only: bool):
    model = pg.PaliGemma(BENCH)
    params = pg.init_params(BENCH, jax.random.key(0))
    opt = optax.adamw(1e-4)
    opt_state = opt.init(params)
    input_mask = np.ones_like(mask_ar)
    # Row j predicts token j + 1: the suffix tokens at PREFIX..L-1 are predicted from rows PREFIX-1..L-2.
    rows = np.arange(PREFIX - 1, PREFIX + SUFFIX - 1)[None].repeat(BATCH, 0)
    targets = tokens[:, PREFIX:]

    def loss_fn(p):
        if target_only:
            logits = model.apply({"params": p}, image, tokens, input_mask, mask_ar, rows)
        else:
            logits = model.apply({"params": p}, image, tokens, input_mask, mask_ar)[:, PREFIX - 1:-1]
        return optax.softmax_cross_entropy_with_integer_labels(logits, targets).mean()

    @functools.partial(jax.jit, donate_argnums=(0, 1))
    def step(p, s):
        loss, grads = jax.value_and_grad(loss_fn)(p)
        updates, s = opt.update(grads, s, p)
        return optax.apply_updates(p, updates), s, loss

    # Backward = twice the forward's matmuls; the optimizer's elementwise work is left out, as in MFU.
    flops = 3 * forward_flops(BENCH, BATCH, PREFIX + SUFFIX, SUFFIX if target_only else PREFIX + SUFFIX)
    state = [params, opt_state]

    def run():
        state[0], state[1], loss = step(*state)
        loss.block_until_ready()

    return run, flops, (model, state)


def jax_decode(model, params, image, tokens, cached: bool, action_rows: bool):
    """`action_rows`: constrained to the 128 action bins as `VLAPolicy.act` decodes (only those embedding rows
    are projected), else over the whole vocabulary as a text model decodes."""
    prompt = jnp.asarray(tokens[:1, :PREFIX])
    mask = jnp.ones_like(prompt, bool)
    ids = jnp.arange(BENCH.vocab.first_action_id, BENCH.vocab.first_action_id + 128) if action_rows else None
    return lambda: decode.generate(model, params, jnp.asarray(image[:1]), prompt, mask, jnp.zeros_like(mask),
                                   max_new_tokens=NEW_TOKENS, use_cache=cached, token_ids=ids).block_until_ready()


def torch_model():
    import torch
    from transformers import GemmaConfig as HFGemma
    from transformers import PaliGemmaConfig, PaliGemmaForConditionalGeneration, SiglipVisionConfig

    v, t = BENCH.vision, BENCH.text
    config = PaliGemmaConfig(
        vision_config=SiglipVisionConfig(hidden_size=v.width, intermediate_size=v.mlp_dim, num_hidden_layers=v.depth,
                                         num_attention_heads=v.num_heads, image_size=v.image_size,
                                         patch_size=v.patch_size, vision_use_head=False),
        text_config=HFGemma(hidden_size=t.width, intermediate_size=t.mlp_dim, num_hidden_layers=t.depth,
                            num_attention_heads=t.num_heads, num_key_value_heads=t.num_kv_heads, head_dim=t.head_dim,
                            vocab_size=BENCH.vocab_size, hidden_activation="gelu_pytorch_tanh"),
        image_token_index=BENCH.vocab.image_token_id, vocab_size=BENCH.vocab_size, projection_dim=t.width,
        hidden_size=t.width,
    )
    torch.manual_seed(0)
    return torch, PaliGemmaForConditionalGeneration(config).float()


def torch_inputs(torch, image, tokens):
    n_img = BENCH.vision.num_patches
    ids = np.concatenate([np.full((BATCH, n_img), BENCH.vocab.image_token_id), tokens], axis=1)
    token_type = np.zeros_like(ids)
    token_type[:, n_img + PREFIX:] = 1
    labels = np.where(token_type == 1, ids, -100)
    pixels = torch.tensor(image.transpose(0, 3, 1, 2) / 127.5 - 1.0, dtype=torch.float32)
    as_t = lambda x: torch.tensor(x, dtype=torch.long)
    return dict(input_ids=as_t(ids), token_type_ids=as_t(token_type), attention_mask=torch.ones_like(as_t(ids)),
                labels=as_t(labels), pixel_values=pixels)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--steps", type=int, default=5, help="timed repetitions per measurement (median)")
    parser.add_argument("--skip_torch", action="store_true", help="only measure cast_jax")
    args = parser.parse_args()
    hugepages.reexec_if_needed()
    rng = np.random.default_rng(0)
    image, tokens, mask_ar = make_batch(rng)
    peak = matmul_flops_per_s()
    rows = []
    model = params = None
    for target_only in (True, False):
        run, flops, (model, state) = jax_train_step(image, tokens, mask_ar, target_only)
        seconds = timed(run, args.steps)
        label = "cast_jax train step (logits at targets only)" if target_only else "cast_jax train step (all logits)"
        rows.append((label, seconds, flops / seconds / peak))
        params = state[0]
    decode_rows = [
        (f"cast_jax decode, {'KV cache' if cached else 'no cache'}, {'action rows' if rows else 'all logits'}",
         timed(jax_decode(model, params, image, tokens, cached, rows), args.steps))
        for rows in (True, False) for cached in (True, False)
    ]
    if not args.skip_torch:
        torch, hf = torch_model()
        torch.set_num_threads(2)
        inputs = torch_inputs(torch, image, tokens)
        opt = torch.optim.AdamW(hf.parameters(), lr=1e-4)

        def torch_step():
            opt.zero_grad()
            hf(**inputs).loss.backward()
            opt.step()

        hf.train()
        torch_seconds = timed(torch_step, args.steps)
        rows.append(("transformers train step (torch, 2 threads)", torch_seconds, float("nan")))
        hf.eval()
        one = {k: v[:1, : BENCH.vision.num_patches + PREFIX] for k, v in inputs.items() if k != "labels"}
        one["pixel_values"] = inputs["pixel_values"][:1]
        for use_cache in (True, False):
            def gen(use_cache=use_cache):
                with torch.no_grad():
                    hf.generate(**one, max_new_tokens=NEW_TOKENS, min_new_tokens=NEW_TOKENS, do_sample=False,
                                use_cache=use_cache)
            decode_rows.append((f"transformers generate, use_cache={use_cache}", timed(gen, args.steps)))

    print(f"\nbench config: {pg.count_params(params):,} parameters, batch {BATCH}, prefix {PREFIX}, suffix {SUFFIX}")
    print(f"huge pages for large allocations: {'on' if 'hugetlb=1' in os.environ.get('GLIBC_TUNABLES', '') else 'off'}")
    print(f"jitted 2048x2048 f32 matmul: {peak / 1e9:.1f} GFLOP/s (reference for 'achieved')\n")
    print(f"{'training step':<48}{'median s':>10}{'achieved':>10}")
    for label, seconds, frac in rows:
        print(f"{label:<48}{seconds:>10.3f}{'' if np.isnan(frac) else f'{frac:>9.1%}':>10}")
    if not args.skip_torch:
        print(f"{'speed-up vs transformers (targets-only / all logits)':<48}"
              f"{rows[2][1] / rows[0][1]:>9.2f}x / {rows[2][1] / rows[1][1]:.2f}x")
    print(f"\n{'decode 16 action tokens, 1 prompt':<48}{'median s':>10}")
    for label, seconds in decode_rows:
        print(f"{label:<48}{seconds:>10.3f}")


if __name__ == "__main__":
    main()
