"""Who draws a counterfactual's action chunk (stage 6): the atomic policy, or, as an ablation, the world itself.

    source = make_source(config)                 # config.counterfactual_actions: atomic_policy | planner
    chunk = source(traj, frame, command, seed)   # [H, 2] robot-frame deltas in waypoint-spacing units, or None

`AtomicPolicyActions` is CAST: the trained atomic policy pi_a samples the command's chunk from the frames the
robot saw up to the decision point. `PlannerActions` is the privileged upper bound that measures what pi_a's
quality costs: the canonical motion of the command (`cast_jax.sim.labeler.primitive_chunk`, the one the oracle
VLM checks for collisions), refused where it would hit something in the generated trajectory's scene. It
needs synthetic-world trajectories (a scene.json beside each traj_data.pkl).
"""

from __future__ import annotations

import io
from collections.abc import Callable
from pathlib import Path

import ml_collections
import numpy as np
from PIL import Image

from cast_jax.atomic_commands import AtomicCommand
from cast_jax.augment.ingest import Trajectory
from cast_jax.errors import ConfigError, InputError
from cast_jax.policies import AtomicPolicy
from cast_jax.sim.constants import ACTION_HORIZON, ROBOT_RADIUS
from cast_jax.sim.labeler import chunk_path, primitive_chunk
from cast_jax.sim.scene import read_scene
from cast_jax.sim.world import World

SOURCES = ("atomic_policy", "planner")
ActionSource = Callable[[Trajectory, int, str, int], "np.ndarray | None"]


class MissingSceneError(InputError, FileNotFoundError):
    """counterfactual_actions=planner on a trajectory without the synthetic world's scene.json."""


def _frame(traj: Trajectory, frame: int, size: tuple[int, int]) -> np.ndarray:
    """Frame `frame` as uint8 [h, w, 3] at the size (h, w)."""
    with Image.open(io.BytesIO(traj.image(frame))) as img:
        img = img.convert("RGB")
        if img.size != (size[1], size[0]):
            img = img.resize((size[1], size[0]), Image.Resampling.BILINEAR)
        return np.asarray(img, np.uint8)


class AtomicPolicyActions:
    """The atomic policy's sample for the command at the decision point, seeded per row."""

    def __init__(self, policy: AtomicPolicy) -> None:
        self.policy = policy

    def observation(self, traj: Trajectory, frame: int) -> tuple[np.ndarray, np.ndarray]:
        """-> images uint8 [context, h, w, 3] ending at `frame`, mask bool [context] (False before the start,
        where the first frame stands in), as the atomic policy saw them in training."""
        context, size = self.policy.config.context, tuple(self.policy.config.input_size)
        indices = np.arange(frame - context + 1, frame + 1)
        images = np.stack([_frame(traj, max(int(i), 0), size) for i in indices])
        return images, indices >= 0

    def __call__(self, traj: Trajectory, frame: int, command: str, seed: int) -> np.ndarray:
        images, mask = self.observation(traj, frame)
        return self.policy.sample(images[None], [command], seed, mask[None])[0]


class PlannerActions:
    """The command's canonical motion from the pose at the decision point; None where it collides."""

    def __init__(self, horizon: int | None = None) -> None:
        self.horizon = ACTION_HORIZON if horizon is None else horizon
        self._worlds: dict[Path, World] = {}

    def _world(self, traj: Trajectory) -> World:
        if traj.path not in self._worlds:
            scene_file = traj.path / "scene.json"
            if not scene_file.is_file():
                raise MissingSceneError(
                    f"{scene_file}: no scene file; --config.counterfactual_actions=planner needs trajectories "
                    "generated in the synthetic world (cast_jax.sim), use atomic_policy for other data")
            self._worlds[traj.path] = read_scene(scene_file).world
        return self._worlds[traj.path]

    def __call__(self, traj: Trajectory, frame: int, command: str, seed: int) -> np.ndarray | None:
        chunk = primitive_chunk(AtomicCommand(command), self.horizon)
        pose = np.array([*traj.positions[frame], traj.yaws[frame]])
        path = chunk_path(pose, chunk, traj.spacing)
        if self._world(traj).clearance(path).min() < ROBOT_RADIUS:
            return None
        return chunk


def check(config: ml_collections.ConfigDict) -> None:
    """ConfigError unless `counterfactual_actions` names a source and that source has what it needs."""
    if config.counterfactual_actions not in SOURCES:
        raise ConfigError(f"--config.counterfactual_actions={config.counterfactual_actions!r}: expected "
                          f"{' or '.join(SOURCES)}")
    if config.counterfactual_actions == "atomic_policy" and not config.atomic_policy:
        raise ConfigError("--config.atomic_policy is required (the atomic-policy run that draws the counterfactual "
                          "actions), or --config.counterfactual_actions=planner for the privileged ablation")


def make_source(config: ml_collections.ConfigDict) -> ActionSource:
    """The configured source; loading the atomic policy raises RunNotFoundError when its run is missing."""
    check(config)
    if config.counterfactual_actions == "planner":
        return PlannerActions()
    return AtomicPolicyActions(AtomicPolicy.load(config.atomic_policy))
