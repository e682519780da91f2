"""Augmentation-pipeline throughput: seconds and rows/s of every stage on N generated trajectories, oracle VLM.

    python benchmarks/bench_augment.py [--trajectories=50] [--cache=/tmp/bench_augment] [--runs=2]

Generates N trajectories (30-50 frames of 32 px by default) and trains the atomic:tiny policy for
--atomic_steps steps, both cached under --cache (or takes --atomic_policy=WORKDIR); then runs the pipeline
(cast_jax.augment.pipeline.run, --config=augment:VARIANT) --runs times, each into a fresh output folder, and prints
per stage the rows it wrote, its seconds (cast_jax.augment.pipeline.run's "seconds") and rows/s. XLA's
compilation cache lives under --cache too: the first run of a fresh cache compiles the policy's sampling
step inside the actions stage, later runs (and later invocations) read it back. The policy's quality does
not change the cost: every proposed pair is sampled, kept or not.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

import jax

from cast_jax.augment import pipeline
from cast_jax.augment.stages import STAGES
from cast_jax.sim.generate import generate
from cast_jax.train.config_loading import config_from_args


def trajectories(cache: Path, n: int, seed: int, image_size: int, frames: tuple[int, int]) -> Path:
    src = cache / f"src_n{n}_s{seed}_px{image_size}_f{frames[0]}-{frames[1]}"
    if not (src / "done").exists():
        shutil.rmtree(src, ignore_errors=True)
        generate(src / "data", num_trajectories=n, seed=seed, image_size=image_size, min_frames=frames[0],
                 max_frames=frames[1])
        (src / "done").touch()
    return src / "data"


def atomic_policy(cache: Path, steps: int) -> str:
    """The atomic:tiny policy trained for `steps` steps on a few generated worlds (cached). Trained in a
    subprocess: the trainer's input pipeline keeps prefetching in the background of the process that ran it."""
    from cast_jax.policies import RunNotFoundError, open_run

    workdir = cache / f"atomic_tiny_steps{steps}"
    try:
        open_run(str(workdir))
        return str(workdir)
    except RunNotFoundError:
        pass
    fields = {"workdir": workdir, "cache_dir": cache / "train_cache", "num_steps": steps, "save_interval": steps,
              "eval_interval": 0, "data.eval_split": "", "batch_size": 16, "optimizer.warmup_steps": 0,
              "data.sim.num_trajectories": 8, "data.sim.val_trajectories": 2, "data.shuffle_buffer": 200}
    subprocess.run([sys.executable, "-m", "cast_jax.train", "--config=atomic:tiny",
                    *(f"--config.{k}={v}" for k, v in fields.items())], check=True, cwd=Path(__file__).parents[1])
    return str(workdir)


def run_once(src: Path, out: Path, policy: str, variant: str) -> dict:
    shutil.rmtree(out, ignore_errors=True)
    config = config_from_args(f"augment:{variant}", [
        ("src", str(src)), ("out", str(out)), ("atomic_policy", policy), ("vlm.backend", "oracle"),
        ("progress", "False")])
    start = time.perf_counter()
    summary = pipeline.run(config)
    seconds = time.perf_counter() - start
    rows = dict(summary["rows_written"])
    rows["write"] = sum(v for k, v in summary["episodes"].items() if k in ("train", "val"))  # episodes
    return {"total_s": seconds, "seconds": summary["seconds"], "rows": rows, "vlm": summary["vlm"]}


def print_run(i: int, r: dict) -> None:
    print(f"\nrun {i}: {r['total_s']:.1f} s in all ({r['vlm']['requests_sent']} VLM requests); "
          "the rest is loading the policy and the trajectory list")
    print(f"{'stage':>16}{'rows':>8}{'seconds':>10}{'rows/s':>10}")
    for stage in (*STAGES, "write", "report"):
        s, n = r["seconds"][stage], r["rows"].get(stage)
        rate = f"{n / s:10.1f}" if n and s > 0 else f"{'':>10}"
        print(f"{stage:>16}{'' if n is None else n:>8}{s:>10.2f}{rate}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--trajectories", type=int, default=50)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--image_size", type=int, default=32)
    parser.add_argument("--frames", type=int, nargs=2, default=[30, 50], metavar=("MIN", "MAX"))
    parser.add_argument("--variant", default="tiny", help="of configs/augment.py")
    parser.add_argument("--atomic_policy", default="", help="an atomic run's workdir (default: train one)")
    parser.add_argument("--atomic_steps", type=int, default=1)
    parser.add_argument("--runs", type=int, default=2)
    parser.add_argument("--cache", default="/tmp/bench_augment")
    args = parser.parse_args()
    cache = Path(args.cache)
    cache.mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", str(cache / "xla"))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)

    src = trajectories(cache, args.trajectories, args.seed, args.image_size, tuple(args.frames))
    policy = args.atomic_policy or atomic_policy(cache, args.atomic_steps)
    print(f"{args.trajectories} trajectories {src}; atomic policy {policy}; {jax.devices()[0].platform}")
    results = []
    for i in range(args.runs):
        results.append(run_once(src, cache / "out", policy, args.variant))
        print_run(i, results[-1])
    print(json.dumps(results))


if __name__ == "__main__":
    main()
