"""Generate GNM-format navigation data from the synthetic worlds (the project's embedded data).

    python -m cast_jax.sim.generate --out=DIR --num_trajectories=N --seed=S [--world=KIND]

writes `DIR/sim_<kind>/<traj>/{0..N-1}.jpg, traj_data.pkl, scene.json`. Each trajectory has its own
seeded world; the same arguments give byte-identical files.
"""

from __future__ import annotations

import argparse
import multiprocessing
import os
import pickle
import sys
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path

import numpy as np
from PIL import Image
from tqdm import tqdm

from cast_jax import cli
from cast_jax.errors import InputError
from cast_jax.outputs import make_fresh
from cast_jax.sim.constants import (
    CAMERA_FOV,
    CAMERA_HEIGHT,
    FRAME_RATE,
    IMAGE_SIZE,
    WAYPOINT_SPACING,
    WORLD_KINDS,
    check_world_kind,
    dataset_name,
)
from cast_jax.sim.explore import ExplorerConfig, explore
from cast_jax.sim.layouts import generate_world
from cast_jax.sim.planner import Planner
from cast_jax.sim.render import Renderer
from cast_jax.sim.scene import Scene, trajectory_sightings, write_scene

JPEG_QUALITY = 90
MIN_IMAGE_SIZE = 8  # the renderer's smallest image
MIN_FRAMES = 2  # a trajectory needs a start and one step


class GenerateArgumentError(InputError, ValueError):
    """A number given to `generate` that cannot make a dataset (counts, sizes, frame bounds, seed)."""


def check_arguments(num_trajectories: int, seed: int, image_size: int, min_frames: int, max_frames: int) -> None:
    """Raises GenerateArgumentError naming every bad number and what it must be, before anything is written."""
    problems: list[str] = []
    if num_trajectories < 1:
        problems.append(f"num_trajectories must be >= 1, got {num_trajectories}")
    if seed < 0:
        problems.append(f"seed must be >= 0, got {seed}")
    if image_size < MIN_IMAGE_SIZE:
        problems.append(f"image_size must be >= {MIN_IMAGE_SIZE} pixels, got {image_size}")
    if min_frames < MIN_FRAMES:
        problems.append(f"min_frames must be >= {MIN_FRAMES}, got {min_frames}")
    if max_frames < min_frames:
        problems.append(f"max_frames must be >= min_frames ({min_frames}), got {max_frames}")
    if problems:
        raise GenerateArgumentError("; ".join(problems))


def trajectory_seed(seed: int, index: int) -> int:
    """The world and explorer seed of trajectory `index` of a run with `seed`."""
    return int(np.random.SeedSequence([int(seed), int(index), 3]).generate_state(1)[0])


def write_trajectory(traj_dir: Path, kind: str, world_seed: int, image_size: int,
                     config: ExplorerConfig) -> None:
    """Explore one new world and write its frames, poses and scene file to `traj_dir`."""
    world = generate_world(kind, world_seed)
    rng = np.random.default_rng(world_seed)
    poses = explore(world, rng, config, Planner(world))
    renderer = Renderer(world, image_size, CAMERA_FOV, CAMERA_HEIGHT)
    traj_dir.mkdir(parents=True)
    for i, image in enumerate(renderer.render_many(poses)):
        Image.fromarray(image).save(traj_dir / f"{i}.jpg", quality=JPEG_QUALITY)
    with open(traj_dir / "traj_data.pkl", "wb") as f:
        pickle.dump({"position": np.ascontiguousarray(poses[:, :2], dtype=np.float64),
                     "yaw": np.ascontiguousarray(poses[:, 2], dtype=np.float64)}, f, protocol=4)
    scene = Scene(world, trajectory_sightings(world, poses), WAYPOINT_SPACING, FRAME_RATE,
                  image_size, CAMERA_HEIGHT, CAMERA_FOV)
    write_scene(traj_dir / "scene.json", scene,
                {"dataset": dataset_name(kind), "trajectory": traj_dir.name,
                 "num_frames": len(poses)})


def generate(
    out_dir: str | Path, num_trajectories: int, seed: int, world: str | None = None,
    image_size: int = IMAGE_SIZE, min_frames: int = 40, max_frames: int = 120,
    progress: bool = True, workers: int = 1,
) -> list[Path]:
    """Write `num_trajectories` explored trajectories under `out_dir` and return their folders.

    Args:
        out_dir: a new or empty folder (anything already in it raises FileExistsError).
        seed: the run's seed; trajectory i uses its own world seeded from (seed, i).
        world: "office", "kitchen" or "park"; None cycles through all three.
        image_size: square image side in pixels.
        min_frames, max_frames: bounds of each trajectory's length in frames (4 Hz).
        workers: processes writing trajectories side by side (0: one per CPU). The files do not depend on it:
            each trajectory is seeded on its own.
    """
    check_arguments(num_trajectories, seed, image_size, min_frames, max_frames)
    if world is not None:
        check_world_kind(world)
    if workers < 0:
        raise ValueError(f"workers must be >= 0 (0: one per CPU), got {workers}")
    config = ExplorerConfig(min_frames=min_frames, max_frames=max_frames)
    out = make_fresh(out_dir)
    kinds = [world or WORLD_KINDS[i % len(WORLD_KINDS)] for i in range(num_trajectories)]
    dirs = [out / dataset_name(kind) / f"s{seed}_{i:05d}" for i, kind in enumerate(kinds)]
    jobs = [(d, kind, trajectory_seed(seed, i), image_size, config)
            for i, (d, kind) in enumerate(zip(dirs, kinds, strict=True))]
    workers = min(workers or os.cpu_count() or 1, num_trajectories)
    bar = tqdm(total=num_trajectories, desc="generating trajectories", disable=not progress)
    if workers <= 1:
        for job in jobs:
            write_trajectory(*job)
            bar.update()
    else:
        # Spawned, not forked: the caller may have started JAX's or TensorFlow's threads.
        with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn")) as pool:
            for done in as_completed([pool.submit(write_trajectory, *job) for job in jobs]):
                done.result()
                bar.update()
    bar.close()
    return dirs


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", required=True, help="new or empty output folder")
    parser.add_argument("--num_trajectories", type=int, required=True)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--world", choices=WORLD_KINDS, default=None,
                        help="one world kind (default: all three in turn)")
    parser.add_argument("--image_size", type=int, default=IMAGE_SIZE)
    parser.add_argument("--min_frames", type=int, default=40)
    parser.add_argument("--max_frames", type=int, default=120)
    parser.add_argument("--workers", type=int, default=0, help="processes (default 0: one per CPU)")
    args = parser.parse_args(argv)
    dirs = generate(args.out, args.num_trajectories, args.seed, args.world, args.image_size,
                    args.min_frames, args.max_frames, workers=args.workers)
    print(f"wrote {len(dirs)} trajectories under {args.out}")


if __name__ == "__main__":
    sys.exit(cli.run(main))
