"""Input-pipeline throughput and peak RSS on an RLDS dataset (default: the `navbench` benchmark dataset).

Measures the full training pipeline: read -> chunk (horizon 8) -> shuffle (encoded) -> decode -> resize to
224 -> batch 32 -> prompt and action tokens (make_model_inputs). Each thread count runs in a fresh
subprocess, so peak RSS is that configuration's own.

    python benchmarks/bench_pipeline.py --data_dir /tmp/navbench/data --threads 1 2 4 [--autotune]
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def run_one(args: argparse.Namespace, threads: int) -> dict:
    import tensorflow as tf

    tf.config.set_visible_devices([], "GPU")
    from cast_jax.data.batches import TokenizerSpec
    from cast_jax.data.config import DataSource, FrameConfig, Normalization, PipelineConfig, TrajectoryConfig
    from cast_jax.data.pipeline import DataPipeline
    from cast_jax.tokenizers import BinActionTokenizer, VocabLayout
    from cast_jax.tokenizers.training import train_sentencepiece

    work = Path(args.work_dir)
    spm = work / "bench.model"
    if not spm.exists():
        train_sentencepiece(["move along the wall", "turn left at the door", "go to the chair"] * 50, spm, 300)
    layout = VocabLayout(num_action_tokens=128)
    spec = TokenizerSpec(str(spm), BinActionTokenizer(128, 8, 2, layout.first_action_id), max_prefix_len=24)
    config = PipelineConfig(
        sources=(DataSource(name=args.dataset, data_dir=args.data_dir, standardize=args.standardize),),
        trajectory=TrajectoryConfig(horizon=8),
        frames=FrameConfig(image_size=(224, 224)),
        batch_size=args.batch_size,
        normalization=Normalization.BOUNDS,
        shuffle_buffer=args.shuffle_buffer,
        num_threads=threads,
        autotune=args.autotune,
        statistics_dir=str(work / "stats"),
    )
    pipeline = DataPipeline(config, tokenizer=spec)  # statistics come from the cache after the first run
    for _ in range(args.warmup):
        next(pipeline)
    start, cpu_start = time.perf_counter(), _cpu_seconds()
    frames = 0
    for _ in range(args.batches):
        frames += len(next(pipeline).image)
    seconds, cpu = time.perf_counter() - start, _cpu_seconds() - cpu_start
    peak_gb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20  # ru_maxrss is KiB on Linux
    # CPU time per frame (all threads) does not depend on what else runs on the machine; on a quiet
    # machine with C cores the pipeline cannot beat C / cpu_per_frame frames/s.
    return {"threads": threads, "frames_per_s": frames / seconds, "cpu_ms_per_frame": 1000 * cpu / frames,
            "peak_rss_gb": peak_gb, "frames": frames}


def _cpu_seconds() -> float:
    usage = resource.getrusage(resource.RUSAGE_SELF)
    return usage.ru_utime + usage.ru_stime


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data_dir", required=True)
    parser.add_argument("--dataset", default="navbench")
    parser.add_argument("--standardize", default="navbench")
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2, 4])
    parser.add_argument("--batch_size", type=int, default=32)
    parser.add_argument("--shuffle_buffer", type=int, default=2000)
    parser.add_argument("--warmup", type=int, default=10, help="batches before timing (fills the shuffle buffer)")
    parser.add_argument("--batches", type=int, default=100)
    parser.add_argument("--work_dir", default=None)
    parser.add_argument("--autotune", action="store_true", help="tf.data autotuning on (PipelineConfig.autotune)")
    parser.add_argument("--_child", type=int, default=None, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.work_dir is None:
        args.work_dir = tempfile.mkdtemp(prefix="bench_pipeline_")
    if args._child is not None:
        print(json.dumps(run_one(args, args._child)))
        return
    rows = []
    for threads in args.threads:
        cmd = [sys.executable, __file__, *sys.argv[1:], "--work_dir", args.work_dir, "--_child", str(threads)]
        out = subprocess.run(cmd, check=True, capture_output=True, text=True).stdout
        rows.append(json.loads(out.strip().splitlines()[-1]))
        r = rows[-1]
        print(f"threads {r['threads']:2d}: {r['frames_per_s']:8.1f} frames/s, "
              f"{r['cpu_ms_per_frame']:.2f} CPU-ms/frame, "
              f"peak RSS {r['peak_rss_gb']:.2f} GB", flush=True)
    print(json.dumps(rows))


if __name__ == "__main__":
    main()
