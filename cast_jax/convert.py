"""Converts PaliGemma checkpoints between big_vision .npz and Hugging Face directories (either way).

    python -m cast_jax.convert --src=PATH --dst=PATH [--num_action_tokens=N] [--tokenizer=SPM_MODEL]

The formats follow from the paths: a .npz file is big_vision, a directory (with config.json, for the
source) is Hugging Face. Tensors stream one at a time (plus one output shard), so a 3B model converts
without two copies in memory. With --num_action_tokens the embedding gains N action rows, initialized from
the statistics of the pretrained rows; an HF output then needs the action bins (--action_horizon,
--action_dim, --action_low, --action_high) unless the source already describes them.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from cast_jax import cli
from cast_jax.tokenizers.action import BinActionTokenizer
from cast_jax.weights import big_vision, hf
from cast_jax.weights.checkpoint import BIG_VISION, HF, Checkpoint, open_checkpoint
from cast_jax.weights.errors import CheckpointError


def destination_format(dst: str | Path) -> str:
    return BIG_VISION if Path(dst).suffix == ".npz" else HF


def _action_tokenizer(checkpoint: Checkpoint, args: argparse.Namespace) -> BinActionTokenizer | None:
    layout = checkpoint.config.vocab
    if layout.num_action_tokens == 0:
        return None
    if args.action_horizon is None and args.action_dim is None and checkpoint.action_tokenizer is not None:
        return checkpoint.action_tokenizer
    if args.action_horizon is None or args.action_dim is None:
        raise CheckpointError(
            f"{args.dst}: {layout.num_action_tokens} action tokens and no action tokenizer in the source: pass "
            "--action_horizon and --action_dim (and --action_low/--action_high if the range is not [-1, 1])"
        )
    return BinActionTokenizer(num_bins=layout.num_action_tokens, horizon=args.action_horizon,
                              action_dim=args.action_dim, first_token_id=layout.first_action_id,
                              low=args.action_low, high=args.action_high)


def convert(args: argparse.Namespace) -> Path:
    checkpoint = open_checkpoint(args.src, num_action_tokens=args.num_action_tokens,
                                 base_vocab_size=args.base_vocab_size, seed=args.seed)
    c = checkpoint.config
    print(f"{checkpoint.path} ({checkpoint.format}): SigLIP {c.vision.width}x{c.vision.depth} at "
          f"{c.vision.image_size}px, Gemma {c.text.width}x{c.text.depth} ({c.text.num_heads} heads, "
          f"{c.text.num_kv_heads} kv), {c.vocab.num_rows} vocabulary rows", file=sys.stderr)
    for note in checkpoint.notes:
        print(f"  {note}", file=sys.stderr)
    if destination_format(args.dst) == BIG_VISION:
        if args.tokenizer:
            print("  --tokenizer ignored: a .npz holds weights only", file=sys.stderr)
        return big_vision.write_npz(checkpoint.tensors, args.dst, dtype=args.dtype, progress=True)
    return hf.write_hf_dir(checkpoint.tensors, c, args.dst, dtype=args.dtype, tokenizer=args.tokenizer,
                           action_tokenizer=_action_tokenizer(checkpoint, args),
                           max_shard_bytes=int(args.max_shard_gb * (1 << 30)), progress=True)


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m cast_jax.convert", description=__doc__.split("\n\n")[0])
    p.add_argument("--src", required=True, help="a big_vision .npz or an HF PaliGemma directory")
    p.add_argument("--dst", required=True, help="a .npz path (big_vision) or a directory (HF)")
    p.add_argument("--num_action_tokens", type=int, default=None,
                   help="action tokens of the output vocabulary (default: as in the source)")
    p.add_argument("--tokenizer", default=None, help="sentencepiece model: also write HF tokenizer files")
    p.add_argument("--base_vocab_size", type=int, default=None,
                   help="rows of a .npz source's base vocabulary (default 257152, or all rows if fewer)")
    p.add_argument("--dtype", default=None, choices=["float32", "bfloat16"], help="output dtype (default: as stored)")
    p.add_argument("--action_horizon", type=int, default=None, help="steps per action chunk")
    p.add_argument("--action_dim", type=int, default=None, help="values per action step")
    p.add_argument("--action_low", type=float, default=-1.0, help="lower end of the normalized action range")
    p.add_argument("--action_high", type=float, default=1.0, help="upper end of the normalized action range")
    p.add_argument("--max_shard_gb", type=float, default=4.0, help="largest safetensors shard, in GiB")
    p.add_argument("--seed", type=int, default=0, help="seed of the new embedding rows")
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    dst = convert(args)
    print(f"wrote {dst}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(cli.run(main))
