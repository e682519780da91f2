"""Throughput of `python -m cast_jax.export_dataset`: episodes per second for --format=rlds and --format=lerobot.

    python benchmarks/bench_export.py [--sources=40] [--frames=40] [--image_size=128] [--runs=2] [--dir=DIR]

Writes a cast_jax dataset of all three branches (per source episode of --frames tagged JPEG frames: the
hindsight episode, two counterfactuals and one atomic segment, as cast_jax.data.testing builds them), then
exports it --runs times into fresh folders in each format and prints episodes/s and frames/s of each run
(TensorFlow's start-up is outside the timed part; run 0 includes tf.data's first tracing).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from cast_jax.data import schema, testing
from cast_jax.export_dataset import FORMATS, export


def branch_episodes(sources: int, frames: int, image_size: int) -> list[schema.Episode]:
    """Per source: hindsight, two counterfactuals branching at 2/3 of the way, one atomic segment."""
    out = []
    for k in range(sources):
        src = testing.tagged_episode("sim_office", f"ep{k}", k, frames, seed=k, image_size=(image_size, image_size),
                                     instructions=[f"go to the door {k}", f"follow the wall {k}"])
        b = 2 * frames // 3
        out.append(src)
        for j, turn in enumerate((0.3, -0.3)):
            heading = src.yaws[b] + turn * np.arange(1, 9)
            path = src.positions[b] + np.cumsum(0.2 * np.stack([np.cos(heading), np.sin(heading)], -1), 0)
            out.append(schema.counterfactual_episode(
                src, start=0, branch_frame=b, counterfactual_positions=np.concatenate([src.positions[b:b + 1], path]),
                instruction=f"turn {'left' if turn > 0 else 'right'} here {k}",
                atomic_command="turn left" if turn > 0 else "turn right", counterfactual_index=j))
        out.append(schema.atomic_episode(src, start=1, end=frames // 3, command="go forward", future=8))
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--sources", type=int, default=40)
    parser.add_argument("--frames", type=int, default=40)
    parser.add_argument("--image_size", type=int, default=128)
    parser.add_argument("--runs", type=int, default=2)
    parser.add_argument("--dir", default=None, help="working folder (default: a temporary one)")
    args = parser.parse_args()
    root = Path(args.dir or tempfile.mkdtemp(prefix="bench_export_"))
    episodes = branch_episodes(args.sources, args.frames, args.image_size)
    src = schema.write_episodes(root / "src", "cast_bench", {"train": episodes})
    observed = sum(int(e.observed.sum()) for e in episodes)
    print(f"{len(episodes)} episodes ({observed} observed frames, {args.image_size} px JPEG) in {src}")
    print(f"{'format':>8} {'run':>4} {'seconds':>8} {'episodes/s':>11} {'frames/s':>9}")
    for fmt in FORMATS:
        for run in range(args.runs):
            start = time.perf_counter()
            export(str(src), str(root / f"{fmt}{run}"), fmt, progress=False)
            seconds = time.perf_counter() - start
            print(f"{fmt:>8} {run:>4} {seconds:>8.2f} {len(episodes) / seconds:>11.1f} {observed / seconds:>9.0f}")


if __name__ == "__main__":
    main()
