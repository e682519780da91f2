"""The scripted explorer: generic, collision-avoiding driving that knows nothing of language.

It picks a leg (approach an object, pass beside one, drive along a structure such as a wall, the windows
or a corridor, or head for a far free spot), plans it with the privileged planner, tracks it with pure
pursuit at the nominal speed, and repeats. What the robot does is thus strongly tied to what it sees (it
drives toward objects, along walls, down corridors, around corners), as in real unlabeled robot data,
and its speed is explained by what it sees: it slows only to turn, and it stops once, at the end, in
front of the object its last leg approached. It never waits mid-way, and it turns on arcs, never on the
spot (backing out on one where a forward arc would touch what it approached): an action chunk holds
positions only, so a turn on the spot reads as standing still, and a policy taught to stand where it
should turn stands there, sees the same frame again and never leaves.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from cast_jax.sim import geometry
from cast_jax.sim.constants import ACTION_HORIZON, FRAME_RATE, NOMINAL_SPEED, ROBOT_RADIUS
from cast_jax.sim.controller import integrate_unicycle
from cast_jax.sim.planner import Goal, NoPathError, Planner
from cast_jax.sim.world import World

APPROACH_ARRIVAL = 0.12  # metres from an approach's goal at which the robot stops


@dataclasses.dataclass(frozen=True)
class ExplorerConfig:
    min_frames: int = 40
    max_frames: int = 120
    speed: float = NOMINAL_SPEED  # m/s
    max_turn_rate: float = 1.6  # rad/s
    lookahead: float = 0.6  # metres along the path
    min_speed: float = 0.3  # fraction of `speed` kept in the sharpest turn: 6 cm a frame, a 0.15 m radius
    along_probability: float = 0.25  # of a leg that follows a structure's guide line

    def __post_init__(self) -> None:
        if not 2 <= self.min_frames <= self.max_frames:
            raise ValueError("need 2 <= min_frames <= max_frames")
        if not 0.0 < self.min_speed <= 1.0:
            raise ValueError(f"min_speed is a fraction of speed in (0, 1], got {self.min_speed}")


def _random_free_pose(planner: Planner, rng: np.random.Generator, clearance: float) -> np.ndarray:
    cells = np.argwhere(planner.free & (planner.clearance > clearance))
    if not len(cells):
        raise NoPathError("no free start position in this world")
    r, c = cells[rng.integers(len(cells))]
    return np.array([*planner.centres[r, c], rng.uniform(-np.pi, np.pi)])


def _choose_leg(world: World, planner: Planner, rng: np.random.Generator, pose: np.ndarray,
                config: ExplorerConfig, approach: bool = False) -> tuple[np.ndarray, bool]:
    """A planned leg (P, 2) from `pose` and whether it approaches an object.

    With `approach`, the leg approaches an object whatever the draw.
    """
    if not approach and world.structures and rng.random() < config.along_probability:  # a wall, windows, corridor
        guide = [tuple(p) for p in world.structures[rng.integers(len(world.structures))].guide]
        if rng.random() < 0.5:
            guide.reverse()
        return planner.plan_route(pose, [Goal.at(point, 0.3) for point in guide]), False
    choice = 0.0 if approach else rng.random()
    obj = world.objects[rng.integers(len(world.objects))]
    if choice < 0.45:  # approach an object, to where the benchmark counts it as reached
        return planner.plan(pose[:2], Goal.near(obj.id, 0.25, 0.4)), True
    if choice < 0.75:  # pass beside an object
        angle = rng.uniform(-np.pi, np.pi)
        point = obj.position + (obj.extent + 0.7) * np.array([np.cos(angle), np.sin(angle)])
        return planner.plan(pose[:2], Goal.at(point, 0.3)), False
    far = _random_free_pose(planner, rng, 0.6)[:2]  # wander somewhere open
    return planner.plan(pose[:2], Goal.at(far, 0.3)), False


def _drive(world: World, path: np.ndarray, pose: np.ndarray, arrival: float,
           config: ExplorerConfig) -> tuple[list[np.ndarray], bool]:
    """Pure pursuit of `path` from `pose`: the poses (one per frame) and whether it came within `arrival` of the end."""
    poses, progress, dt = [], 0, 1.0 / FRAME_RATE
    for _ in range(int(3 * geometry.path_length(path) / (config.speed * dt)) + 20):
        position = pose[:2]
        dists = np.linalg.norm(path[progress:] - position, axis=1)
        progress += int(np.argmin(dists[: max(1, int(2.0 / 0.1))]))
        if np.linalg.norm(path[-1] - position) < arrival:
            return poses, True
        arc = np.cumsum(np.linalg.norm(np.diff(path[progress:], axis=0), axis=1))
        ahead = progress + 1 + int(np.searchsorted(arc, config.lookahead))
        target = geometry.to_robot_frame(path[min(ahead, len(path) - 1)], pose)
        alpha = float(np.arctan2(target[1], target[0]))
        # Pure pursuit, slowing (to min_speed, not to a halt) as the path lies farther off to the side.
        speed = config.speed * float(np.clip(1.2 - abs(alpha) / 0.9, config.min_speed, 1.0))
        turn = float(np.clip(2.0 * max(speed, 0.3) * np.sin(alpha) / config.lookahead,
                             -config.max_turn_rate, config.max_turn_rate))
        steps = integrate_unicycle(pose, speed, turn, dt, 5)
        clear = world.clearance(steps[:, :2]).min() >= ROBOT_RADIUS  # checked once per candidate
        for fallback in (-config.min_speed * config.speed, 0.0):  # too close ahead: back out, else turn on the spot
            if clear:
                break
            steps = integrate_unicycle(pose, fallback, turn, dt, 5)
            clear = world.clearance(steps[:, :2]).min() >= ROBOT_RADIUS
        if not clear:
            break  # should not happen on a planned path; end the leg rather than collide
        pose = steps[-1]
        poses.append(pose)
    return poses, False


def explore(world: World, rng: np.random.Generator, config: ExplorerConfig | None = None,
            planner: Planner | None = None) -> np.ndarray:
    """A trajectory of poses (N, 3) at the frame rate, N drawn in [min_frames, max_frames].

    It ends with an approach and the robot standing in front of the object, long enough that 2-6 frames
    see a whole chunk of standing still (half the recording if it is too short for that): every
    trajectory shows stopping (the atomic policy's "stop" has data), and the robot stops only in front of
    what it approached. The legs are driven to the end and the recording is their last N frames.
    """
    config = config or ExplorerConfig()
    planner = planner or Planner(world)
    frames = int(rng.integers(config.min_frames, config.max_frames + 1))
    pose = _random_free_pose(planner, rng, 0.6)
    poses, failures, arrived = [pose], 0, False
    while len(poses) < frames or not arrived:
        last = len(poses) >= frames  # the recording is long enough: end with an approach
        try:
            path, approach = _choose_leg(world, planner, rng, pose, config, approach=last)
        except NoPathError:
            path, approach = None, False
        if path is None or geometry.path_length(path) < 1.0:
            failures += 1
            if failures > 50:
                raise NoPathError(f"explorer found no goals in {world.kind} seed {world.seed}")
            continue
        # An approach ends at its goal (the step is 0.2 m, so some frame lands this near); other legs need not.
        leg, reached = _drive(world, path, pose, APPROACH_ARRIVAL if approach else 0.25, config)
        poses += leg
        pose = poses[-1]
        arrived = approach and reached
        failures += last and not arrived
    halt = min(int(rng.integers(ACTION_HORIZON + 2, ACTION_HORIZON + 7)), frames // 2)
    trajectory = np.array((poses + [pose] * halt)[-frames:])
    trajectory[:, 2] = geometry.wrap_angle(trajectory[:, 2])
    return trajectory
