"""Throughput of the synthetic world: rendered frames per second and trajectories per minute.

    python benchmarks/bench_sim.py [--frames=600] [--trajectories=12] [--image_size=128]
        [--pictures=docs]

Rendering is timed one frame per call (as closed-loop evaluation draws them) and in batches
(`Renderer.render_many`, as the generator draws them). With --pictures, also writes
docs/sim_frames.png (rendered frames from each world kind).
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

import numpy as np
from PIL import Image

from cast_jax.sim import generate, generate_world
from cast_jax.sim.constants import WORLD_KINDS
from cast_jax.sim.explore import explore
from cast_jax.sim.render import Renderer


def render_throughput(frames: int, image_size: int, batched: bool = False) -> float:
    """Frames per second, rendering explored poses in one world of each kind (setup not timed)."""
    total, elapsed = 0, 0.0
    for kind in WORLD_KINDS:
        world = generate_world(kind, 0)
        poses = explore(world, np.random.default_rng(0))
        renderer = Renderer(world, image_size)
        n = frames // len(WORLD_KINDS)
        picked = poses[np.arange(n) % len(poses)]
        start = time.perf_counter()
        if batched:
            renderer.render_many(picked)
        else:
            for pose in picked:
                renderer.render(pose)
        elapsed += time.perf_counter() - start
        total += n
    return total / elapsed


def generation_throughput(trajectories: int, image_size: int, workers: int) -> tuple[float, float]:
    """Trajectories per minute and frames per trajectory of the full generator (JPEGs included)."""
    with tempfile.TemporaryDirectory() as tmp:
        start = time.perf_counter()
        dirs = generate(Path(tmp) / "data", trajectories, seed=0, image_size=image_size,
                        progress=False, workers=workers)
        elapsed = time.perf_counter() - start
        frames = np.mean([len(list(d.glob("*.jpg"))) for d in dirs])
    return trajectories / elapsed * 60.0, float(frames)


def frames_picture(path: Path, image_size: int) -> None:
    """A grid of rendered frames: one row per world kind, along an explored trajectory."""
    rows = []
    for kind in WORLD_KINDS:
        world = generate_world(kind, 1)
        poses = explore(world, np.random.default_rng(1))
        renderer = Renderer(world, image_size)
        picks = np.linspace(0, len(poses) - 1, 5).astype(int)
        rows.append(np.concatenate([renderer.render(poses[i]) for i in picks], axis=1))
    Image.fromarray(np.concatenate(rows, axis=0)).save(path, optimize=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--frames", type=int, default=600)
    parser.add_argument("--trajectories", type=int, default=12)
    parser.add_argument("--image_size", type=int, default=128)
    parser.add_argument("--pictures", default=None, help="folder for sim_frames.png")
    args = parser.parse_args()
    fps = render_throughput(args.frames, args.image_size)
    print(f"render: {fps:.0f} frames/s ({fps * 60:.0f} frames/min) at {args.image_size}px")
    fps = render_throughput(args.frames, args.image_size, batched=True)
    print(f"render_many: {fps:.0f} frames/s ({fps * 60:.0f} frames/min) at {args.image_size}px, in batches")
    per_min, frames = generation_throughput(args.trajectories, args.image_size, workers=1)
    print(f"generate: {per_min:.1f} trajectories/min ({frames:.0f} frames each on average)")
    per_min, _ = generation_throughput(args.trajectories, args.image_size, workers=0)
    print(f"generate, one process per CPU ({os.cpu_count()}): {per_min:.1f} trajectories/min")
    if args.pictures:
        out = Path(args.pictures) / "sim_frames.png"
        frames_picture(out, args.image_size)
        print(f"wrote {out}")


if __name__ == "__main__":
    main()
