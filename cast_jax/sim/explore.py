"""The scripted explorer: generic, collision-avoiding driving that knows nothing of language.

It picks a goal (approach an object, pass beside one, or head for a far free spot), plans a path
with the privileged planner, tracks it with pure pursuit at the nominal speed, sometimes pauses at
the end of a leg, and repeats. What the robot does is thus strongly tied to what it sees (it
drives toward objects, down corridors, around corners), as in real unlabeled robot data.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from cast_jax.sim import geometry
from cast_jax.sim.constants import FRAME_RATE, NOMINAL_SPEED, ROBOT_RADIUS
from cast_jax.sim.controller import integrate_unicycle
from cast_jax.sim.planner import Goal, NoPathError, Planner
from cast_jax.sim.world import World


@dataclasses.dataclass(frozen=True)
class ExplorerConfig:
    min_frames: int = 40
    max_frames: int = 120
    speed: float = NOMINAL_SPEED  # m/s
    max_turn_rate: float = 1.6  # rad/s
    lookahead: float = 0.6  # metres along the path
    pause_probability: float = 0.3  # of pausing 2-6 frames after a leg

    def __post_init__(self) -> None:
        if not 2 <= self.min_frames <= self.max_frames:
            raise ValueError("need 2 <= min_frames <= max_frames")


def _random_free_pose(planner: Planner, rng: np.random.Generator, clearance: float) -> np.ndarray:
    cells = np.argwhere(planner.free & (planner.clearance > clearance))
    if not len(cells):
        raise NoPathError("no free start position in this world")
    r, c = cells[rng.integers(len(cells))]
    return np.array([*planner.centres[r, c], rng.uniform(-np.pi, np.pi)])


def _choose_goal(world: World, planner: Planner, rng: np.random.Generator) -> Goal:
    choice = rng.random()
    obj = world.objects[rng.integers(len(world.objects))]
    if choice < 0.45:  # approach an object and stop in front of it
        return Goal.near(obj.id, 0.35, 0.8)
    if choice < 0.75:  # pass beside an object
        angle = rng.uniform(-np.pi, np.pi)
        point = obj.position + (obj.extent + 0.7) * np.array([np.cos(angle), np.sin(angle)])
        return Goal.at(point, 0.3)
    far = _random_free_pose(planner, rng, 0.6)[:2]  # wander somewhere open
    return Goal.at(far, 0.3)


def explore(world: World, rng: np.random.Generator, config: ExplorerConfig | None = None,
            planner: Planner | None = None) -> np.ndarray:
    """A trajectory of poses (N, 3) at the frame rate, N drawn in [min_frames, max_frames]."""
    config = config or ExplorerConfig()
    planner = planner or Planner(world)
    frames = int(rng.integers(config.min_frames, config.max_frames + 1))
    dt = 1.0 / FRAME_RATE
    pose = _random_free_pose(planner, rng, 0.6)
    poses = [pose]
    failures = 0
    while len(poses) < frames:
        try:
            path = planner.plan(pose[:2], _choose_goal(world, planner, rng))
        except NoPathError:
            path = None
        if path is None or geometry.path_length(path) < 1.0:
            failures += 1
            if failures > 50:
                raise NoPathError(f"explorer found no goals in {world.kind} seed {world.seed}")
            continue
        progress = 0
        while len(poses) < frames:
            position = pose[:2]
            dists = np.linalg.norm(path[progress:] - position, axis=1)
            progress += int(np.argmin(dists[: max(1, int(2.0 / 0.1))]))
            if np.linalg.norm(path[-1] - position) < 0.25:
                break
            arc = np.cumsum(np.linalg.norm(np.diff(path[progress:], axis=0), axis=1))
            ahead = progress + 1 + int(np.searchsorted(arc, config.lookahead))
            target = geometry.to_robot_frame(path[min(ahead, len(path) - 1)], pose)
            alpha = float(np.arctan2(target[1], target[0]))
            # Pure pursuit; turn on the spot when the path lies well off to the side.
            speed = config.speed * float(np.clip(1.2 - abs(alpha) / 0.9, 0.0, 1.0))
            turn = float(np.clip(2.0 * max(speed, 0.3) * np.sin(alpha) / config.lookahead,
                                 -config.max_turn_rate, config.max_turn_rate))
            steps = integrate_unicycle(pose, speed, turn, dt, 5)
            if world.clearance(steps[:, :2]).min() < ROBOT_RADIUS:
                break  # should not happen on a planned path; end the leg rather than collide
            pose = steps[-1]
            poses.append(pose)
        if rng.random() < config.pause_probability:
            poses += [pose] * int(rng.integers(2, 7))
    trajectory = np.array(poses[:frames])
    trajectory[:, 2] = geometry.wrap_angle(trajectory[:, 2])
    return trajectory
