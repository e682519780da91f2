"""Synthetic navigation worlds: embedded default data and a closed-loop steerability benchmark.

Library entry points:
  * `generate(out_dir, num_trajectories, seed, world=None, image_size=128)`: GNM-format data.
  * `OracleLabeler(scene, positions, yaws)` / `OracleLabeler.from_dir(traj_dir)`: hindsight and
    counterfactual instructions from privileged scene knowledge.
  * `run_evaluation(policy, out_dir, tasks=None, trials=5, seed=0)`: the 27-task benchmark.
"""

from cast_jax.sim.constants import (
    ACTION_HORIZON,
    DATASET_NAMES,
    FRAME_RATE,
    WAYPOINT_SPACING,
    WORLD_KINDS,
)
from cast_jax.sim.evaluation import PolicyOutputError, run_evaluation
from cast_jax.sim.generate import generate
from cast_jax.sim.labeler import Counterfactual, OracleLabeler
from cast_jax.sim.layouts import generate_world
from cast_jax.sim.render import Renderer
from cast_jax.sim.scene import load_trajectory, read_scene
from cast_jax.sim.tasks import TASKS, BenchmarkTask, build_benchmark_task

__all__ = [
    "ACTION_HORIZON", "DATASET_NAMES", "FRAME_RATE", "TASKS", "WAYPOINT_SPACING", "WORLD_KINDS",
    "BenchmarkTask", "Counterfactual", "OracleLabeler", "PolicyOutputError", "Renderer",
    "build_benchmark_task", "generate", "generate_world", "load_trajectory", "read_scene", "run_evaluation",
]
