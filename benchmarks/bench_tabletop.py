"""Throughput of the tabletop world: rendered frames per second and scripted demonstrations per minute.

    python benchmarks/bench_tabletop.py [--demos=20] [--image_size=128] [--pictures=docs]

With --pictures, also writes docs/tabletop_frames.png (a put with distractors: start, grasp, carry, release).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
from PIL import Image

from cast_jax.tabletop.demos import demo_setup, record, scripted_demo
from cast_jax.tabletop.gripper import initial_state, step
from cast_jax.tabletop.planner import PlannerConfig
from cast_jax.tabletop.render import Renderer
from cast_jax.tabletop.tasks import build_trial


def demo_throughput(demos: int, image_size: int) -> tuple[float, float, float]:
    """Demonstrations per minute, frames per second of rendering alone, and frames per demonstration."""
    start, frames = time.perf_counter(), 0
    for seed in range(demos):
        frames += len(scripted_demo(seed, image_size))
    per_minute = demos / (time.perf_counter() - start) * 60.0
    scene = demo_setup(0)[0]
    renderer, states = Renderer(scene, image_size), []  # the states of a short random walk
    state, rng = initial_state(scene), np.random.default_rng(0)
    for _ in range(100):
        states.append(state)
        state = step(scene, state, np.append(rng.uniform(-0.03, 0.03, 6), 1.0))
    start = time.perf_counter()
    for s in states:
        renderer.render(s)
    return per_minute, len(states) / (time.perf_counter() - start), frames / demos


def frames_picture(path: Path, size: int = 160) -> None:
    trial = build_trial("put/block_in_bowl/distractors", 0, 3)
    demo = record(trial.scene, trial.goal, trial.start, PlannerConfig(), Renderer(trial.scene, size))
    picks = [0] + [demo.phases.index(p) for p in ("grasp", "transport", "release")]
    gap = ((0, 0), (0, 4), (0, 0))
    strip = np.concatenate([np.pad(demo.frames[i], gap, constant_values=255) for i in picks], axis=1)[:, :-4]
    Image.fromarray(strip).save(path, optimize=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--demos", type=int, default=20)
    parser.add_argument("--image_size", type=int, default=128)
    parser.add_argument("--pictures", type=Path, default=None)
    args = parser.parse_args()
    per_minute, fps, length = demo_throughput(args.demos, args.image_size)
    print(f"{args.image_size} px: {fps:.0f} frames/s rendered, {per_minute:.0f} demonstrations/min "
          f"({length:.0f} steps each, rendering and planning)")
    if args.pictures is not None:
        frames_picture(args.pictures / "tabletop_frames.png")


if __name__ == "__main__":
    main()
