"""The paper's pi_a + planning baseline: the trained atomic policy driven by a privileged command chooser.

    policy = HierarchicalPolicy.load("runs/atomic")      # an atomic-policy run (--config=atomic)
    results = cast_jax.sim.evaluation.run_evaluation(policy, "out/hierarchical")
    # or: python -m cast_jax.evaluate --policy=hierarchical:runs/atomic --out=out/hierarchical

At every 4 Hz call the high level, `CommandOracle`, picks one of the six atomic commands from the
privileged planner's route to the task's goal (the route `cast_jax.sim.policies.OraclePolicy` follows),
and the low level, the atomic policy pi_a, turns that command and the context frames into the chunk. The
paper's high level is a VLM reading the camera; this one knows the world, so the baseline measures how
well pi_a executes well-chosen commands (an upper bound on the paper's baseline, whose VLM also errs).

The chooser reads the route's next chunk as the atomic decomposition reads a segment: the heading change
at the end of the chunk and its displacement (`cast_jax.augment.decompose.chunk_motion`, as `chunk_band`
does) labeled by `cast_jax.atomic_commands.command_for_motion`. "stop" is said at the goal only (within
`goal_radius` of the route's end); before it, a chunk is read by its heading alone, and a heading
between the adjust and the turn bands takes the nearer of the two.
"""

from __future__ import annotations

import math

import numpy as np

from cast_jax.atomic_commands import ADJUST_YAW_MAX, TURN_YAW, AtomicCommand, command_for_motion
from cast_jax.augment.decompose import REFERENCE_SPACING, chunk_motion
from cast_jax.policies.atomic import AtomicPolicy
from cast_jax.sim.constants import ACTION_HORIZON
from cast_jax.sim.policies import OraclePolicy, TrialStart

KIND = "hierarchical"  # cast_jax.evaluate's --policy=hierarchical:ATOMIC_WORKDIR


def command_for_chunk(chunk: np.ndarray) -> AtomicCommand:
    """The atomic command of a route chunk that does not end at the goal (never "stop").

    Args:
      chunk: [H, 2] per-step deltas in the robot frame, in waypoint-spacing units.
    """
    heading, steps = (float(v) for v in chunk_motion(np.asarray(chunk, np.float64), xp=np))
    command = command_for_motion(heading, steps * REFERENCE_SPACING)
    if command is None or command == AtomicCommand.STOP:  # the route's last metres, or between bands
        command = command_for_motion(heading, math.inf)
    if command is None:  # ADJUST_YAW_MAX < |heading| <= TURN_YAW
        left = heading > 0
        if abs(heading) >= 0.5 * (ADJUST_YAW_MAX + TURN_YAW):
            command = AtomicCommand.TURN_LEFT if left else AtomicCommand.TURN_RIGHT
        else:
            command = AtomicCommand.ADJUST_LEFT if left else AtomicCommand.ADJUST_RIGHT
    return command


class CommandOracle:
    """Privileged high level: the atomic command that follows the planner's route to the task's goal.

    Uses the benchmark's privileged hooks: `reset(trial)` plans the route, `observe_pose(pose)` before each
    `command()`. The route is replanned when the robot strays `replan_distance` metres from it.
    """

    def __init__(self, horizon: int = ACTION_HORIZON, goal_radius: float = 0.2,
                 replan_distance: float = 0.6) -> None:
        if goal_radius <= 0:
            raise ValueError(f"goal_radius must be > 0 metres, got {goal_radius}")
        self.goal_radius = goal_radius
        self._route = OraclePolicy(horizon, replan_distance)

    def reset(self, trial: TrialStart) -> None:
        self._route.reset(trial)
        self._route.observe_pose(np.asarray(trial.start, np.float64))

    def observe_pose(self, pose: np.ndarray) -> None:
        self._route.observe_pose(pose)

    def route_chunk(self) -> np.ndarray:
        """[H, 2] the route's next chunk from the last observed pose (what the oracle policy would drive)."""
        return self._route(None, "")

    def command(self) -> AtomicCommand:
        """"stop" within `goal_radius` of the route's end, else `command_for_chunk` of the route's next chunk."""
        if self._route.distance_to_goal() < self.goal_radius:
            return AtomicCommand.STOP
        return command_for_chunk(self.route_chunk())


class HierarchicalPolicy:
    """pi_a + planning: `CommandOracle` picks the atomic command, the atomic policy draws the chunk.

    A benchmark policy (cast_jax.sim.policies) with `context` = the atomic policy's context frames: it is
    called with the trial's last frames and their mask, which go to `AtomicPolicy.sample` as its images and
    `image_mask`; frames are resized to the policy's input size by the input pipeline's own resize
    (`cast_jax.data.frames.decode_resize`). Each call's sample is seeded by (seed, trial seed, call index),
    so equal trials give equal rollouts. `commands` lists the current trial's commands, one per call.
    """

    def __init__(self, atomic: AtomicPolicy, chooser: CommandOracle | None = None, seed: int = 0) -> None:
        self.atomic = atomic
        self.chooser = chooser or CommandOracle(horizon=atomic.config.horizon)
        self.seed = seed
        self.context = int(atomic.config.context)
        self.commands: list[AtomicCommand] = []
        self._trial_seed = 0

    @classmethod
    def load(cls, workdir: str, step: int | None = None, *, seed: int = 0, goal_radius: float = 0.2,
             **sampler) -> HierarchicalPolicy:
        """The atomic policy of checkpoint `step` of the atomic run in `workdir` (RunNotFoundError when there is
        none, or the run is not an atomic-policy run); `sampler`: AtomicPolicy's method, ddim_steps, eta."""
        atomic = AtomicPolicy.load(workdir, step, **sampler)
        return cls(atomic, CommandOracle(horizon=atomic.config.horizon, goal_radius=goal_radius), seed)

    def reset(self, trial: TrialStart) -> None:
        self.chooser.reset(trial)
        self.commands, self._trial_seed = [], int(trial.seed)

    def observe_pose(self, pose: np.ndarray) -> None:
        self.chooser.observe_pose(pose)

    def _frames(self, image: np.ndarray) -> np.ndarray:
        """uint8 [context, S, S, 3] (or [S, S, 3] when context is 1) -> [context, h, w, 3] at the input size."""
        frames = np.asarray(image)
        if frames.ndim == 3:
            frames = frames[None]
        if frames.dtype != np.uint8 or frames.ndim != 4 or frames.shape[0] != self.context:
            raise ValueError(f"expected uint8 [{self.context}, S, S, 3] frames, got {frames.dtype} {frames.shape}")
        size = tuple(self.atomic.config.input_size)
        if frames.shape[1:3] == size:
            return frames
        import tensorflow as tf  # deferred, as in VLAPolicy: only a resize needs it

        from cast_jax.data.frames import decode_resize

        return np.stack([decode_resize(tf.io.encode_png(f), tf.constant(True), size).numpy() for f in frames])

    def __call__(self, image: np.ndarray, instruction: str, image_mask: np.ndarray | None = None) -> np.ndarray:
        """The atomic policy's chunk [H, 2] for the chosen command; `instruction` is the task's (the chooser
        knows the goal already)."""
        frames = self._frames(image)
        mask = np.ones(self.context, bool) if image_mask is None else np.asarray(image_mask, bool)
        command = self.chooser.command()
        self.commands.append(command)
        seed = int(np.random.SeedSequence([self.seed, self._trial_seed, len(self.commands)]).generate_state(1)[0] >> 1)
        return self.atomic.sample(frames[None], [command.value], seed, mask[None])[0]
