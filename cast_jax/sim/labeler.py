"""The oracle labeler: instructions from privileged scene knowledge, standing in for the VLM.

`OracleLabeler(scene, positions, yaws)` answers the two questions the CAST pipeline asks a VLM:
  * `hindsight(start, end)`: instructions the trajectory span [start, end] satisfies ("move to the
    blue garbage bin", "move along the glass wall on the left", "move to the left of the pillar");
  * `counterfactuals(frame)`: at a decision point, feasible alternative instructions, each with the
    atomic command that starts it, all different from the command actually executed there.
Every claim is checked geometrically against the world, so labels are correct by construction
(the paper's VLM labels were about 60-70% accurate).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from cast_jax import atomic_commands as ac
from cast_jax.atomic_commands import AtomicCommand
from cast_jax.sim import detectors, geometry, references
from cast_jax.sim.constants import ACTION_HORIZON, ROBOT_RADIUS
from cast_jax.sim.scene import Scene, load_trajectory
from cast_jax.sim.world import SceneObject

# Yaw change (rad) and speed (fraction of nominal) of the canonical motion behind each command,
# over one action chunk; used to check that a counterfactual is collision-free.
_PRIMITIVES: dict[AtomicCommand, tuple[float, float]] = {
    AtomicCommand.TURN_LEFT: (np.pi / 2, 0.5),
    AtomicCommand.TURN_RIGHT: (-np.pi / 2, 0.5),
    AtomicCommand.ADJUST_LEFT: (0.3, 1.0),
    AtomicCommand.ADJUST_RIGHT: (-0.3, 1.0),
    AtomicCommand.GO_FORWARD: (0.0, 1.0),
    AtomicCommand.STOP: (0.0, 0.0),
}


# Where counterfactual instructions look (radians of bearing, metres): an object beyond TURN_BEARING is the goal
# of a turn, one within VEER_BEARING is straight ahead; objects farther than GOAL_RANGE are not named.
TURN_BEARING = 0.35
VEER_BEARING = 0.12
GOAL_RANGE = 6.0
PASS_RANGE = 3.5  # an object ahead this near can be passed on either side
ALONG_REACH = 1.5  # a structure's guide this near can be followed
ALONG_NEAR = 0.6  # ... by going forward when this near sideways, else by veering toward it


@dataclasses.dataclass(frozen=True)
class Counterfactual:
    command: AtomicCommand
    instruction: str


def command_toward(bearing: float) -> AtomicCommand:
    """The atomic command that heads for something at `bearing` (radians, left positive): a turn beyond TURN_BEARING,
    a veer beyond VEER_BEARING, else going forward (the thresholds of the counterfactual instructions)."""
    side = "LEFT" if bearing > 0 else "RIGHT"
    if abs(bearing) > TURN_BEARING:
        return AtomicCommand[f"TURN_{side}"]
    return AtomicCommand[f"ADJUST_{side}"] if abs(bearing) > VEER_BEARING else AtomicCommand.GO_FORWARD


def arc_chunk(total_turn: float, speed: float, horizon: int = ACTION_HORIZON) -> np.ndarray:
    """[horizon, 2] robot-frame per-step deltas (waypoint-spacing units) of an arc of constant curvature and speed
    whose heading turns by `total_turn` radians over the chunk."""
    heading = total_turn * (np.arange(horizon) + 0.5) / horizon
    return speed * np.stack([np.cos(heading), np.sin(heading)], axis=-1)


def primitive_chunk(command: AtomicCommand, horizon: int = ACTION_HORIZON) -> np.ndarray:
    """[horizon, 2] the canonical motion for `command` as a chunk (an arc, `arc_chunk`)."""
    return arc_chunk(*_PRIMITIVES[command], horizon)


def bearing_chunk(bearing: float, horizon: int = ACTION_HORIZON) -> np.ndarray:
    """[horizon, 2] the arc that heads for something at `bearing` (radians, left positive) exactly: its heading
    turns by twice the bearing, so the chunk's end lies on the line of sight, at most a quarter turn (TURN_LEFT's),
    the speed falling from GO_FORWARD's to TURN_LEFT's as the turn grows. Unlike `command_toward`'s five motions
    it tells every bearing apart, so a model must find where the object is, not only on which side."""
    quarter, slow = _PRIMITIVES[AtomicCommand.TURN_LEFT]
    fast = _PRIMITIVES[AtomicCommand.GO_FORWARD][1]
    turn = float(np.clip(2.0 * bearing, -quarter, quarter))
    return arc_chunk(turn, fast + (slow - fast) * abs(turn) / quarter, horizon)


def chunk_path(pose: np.ndarray, chunk: np.ndarray, spacing: float) -> np.ndarray:
    """World positions [H, 2] of a robot-frame chunk [H, 2] (waypoint-spacing units) driven from pose (x, y, yaw)."""
    return geometry.to_world_frame(np.cumsum(spacing * chunk, axis=0), pose)


def primitive_path(pose: np.ndarray, command: AtomicCommand, spacing: float,
                   horizon: int = ACTION_HORIZON) -> np.ndarray:
    """World positions (horizon, 2) of the canonical motion for `command` from `pose`."""
    return chunk_path(pose, primitive_chunk(command, horizon), spacing)


class OracleLabeler:
    """Labels one trajectory: its scene plus positions (N, 2) and yaws (N,)."""

    def __init__(self, scene: Scene, positions: np.ndarray, yaws: np.ndarray) -> None:
        positions, yaws = np.asarray(positions, np.float64), np.asarray(yaws, np.float64).reshape(-1)
        if positions.shape != (len(yaws), 2) or len(scene.frames) != len(yaws):
            raise ValueError(
                f"positions {positions.shape}, yaws {yaws.shape} and {len(scene.frames)} scene "
                "frames disagree"
            )
        self.scene, self.world = scene, scene.world
        self.positions, self.yaws = positions, yaws

    @classmethod
    def from_dir(cls, traj_dir: str | Path) -> OracleLabeler:
        """Label a generated trajectory folder (reads its pickle: trusted folders only)."""
        return cls(*load_trajectory(traj_dir))

    def pose(self, i: int) -> np.ndarray:
        return np.array([*self.positions[i], self.yaws[i]])

    def _visible(self, frame: int) -> list[tuple[SceneObject, float, float]]:
        """(object, bearing, distance) of what frame `frame` shows, nearest first."""
        return [(self.world.object(s.id), s.bearing, s.distance) for s in self.scene.frames[frame]]

    # -- hindsight --------------------------------------------------------------------------

    def hindsight(self, start: int, end: int) -> list[str]:
        """Instructions that the span of frames [start, end] (inclusive) satisfies."""
        if not 0 <= start < end < len(self.yaws):
            raise ValueError(f"need 0 <= start < end < {len(self.yaws)}, got {start}, {end}")
        p = self.positions[start: end + 1]
        rollout = detectors.Rollout(p)
        labels: list[str] = []
        seen_at_start = {o.id for o, _, _ in self._visible(start)}
        for obj in self.world.objects:
            refs = references.object_references(self.world, obj, self.pose(start))
            d = obj.distance(p)
            if d[-1] <= detectors.REACH_DISTANCE and d[0] - d[-1] >= 1.0:  # ends where the benchmark says reached
                labels += [f"move to {ref}" for ref in refs]
            elif obj.id in seen_at_start and d[0] - d[-1] >= 1.0:
                for side in ("left", "right"):
                    if detectors.beside(self.world, rollout, obj.id, side):
                        labels += [f"move to the {side} of {ref}" for ref in refs]
            closest = int(np.argmin(d))
            if d[closest] <= 1.2 and 0 < closest < len(p) - 3 and d[-1] > d[closest] + 0.5:
                local = geometry.to_robot_frame(obj.position, self.pose(start + closest))
                if abs(local[1]) > abs(local[0]):  # beside the robot at the closest point
                    labels += [f"move past {ref} on the {'left' if local[1] > 0 else 'right'}" for ref in refs]
        for structure in self.world.structures:
            if detectors.along(self.world, rollout, (structure.id,)):
                lateral = self._structure_lateral(structure, p, start)
                labels += [_follow(name) for name in references.structure_names(self.world, structure, lateral)]
        turn = float(geometry.wrap_angle(self.yaws[end] - self.yaws[start]))
        travel = geometry.path_length(p)
        if abs(turn) > 1.2:
            labels.append(f"turn {'left' if turn > 0 else 'right'}")
        elif not labels and travel > 1.5 and abs(turn) < 0.3:
            labels.append("go straight ahead")
        if travel < 0.3:
            labels.append("stay where you are")
        return labels

    def _structure_lateral(self, structure, p: np.ndarray, start: int) -> float:
        """Where a followed structure lies across the robot's heading (> 0 left): for a wall, its guide at the
        robot's closest approach; for a corridor (a guide line only), the corridor from the window's start."""
        guide = np.array(structure.guide)
        if not structure.members:
            return float(geometry.to_robot_frame(guide.mean(axis=0), self.pose(start))[1])
        d = self.world.distance_to(structure.id, p)
        i = int(np.argmin(d))
        nearest = guide[np.argmin(np.linalg.norm(guide - p[i], axis=1))]
        return float(geometry.to_robot_frame(nearest, self.pose(start + i))[1])

    # -- counterfactuals ----------------------------------------------------------------------

    def executed_command(self, frame: int) -> AtomicCommand | None:
        """The atomic command of the motion from `frame` over the next MAX_SEGMENT_STEPS steps."""
        end = min(frame + ac.MAX_SEGMENT_STEPS, len(self.yaws) - 1)
        if end == frame:
            return AtomicCommand.STOP
        travel = float(np.linalg.norm(self.positions[end] - self.positions[frame]))
        return ac.command_for_motion(self.yaws[end] - self.yaws[frame], travel)

    def counterfactuals(self, frame: int) -> list[Counterfactual]:
        """Feasible alternatives at `frame`, one per atomic command other than the executed one.

        Stopping is an alternative only in front of something to stop at: "stop here" in open space would be
        offered at every decision point, a quarter of all counterfactuals, each teaching that the frame in
        view is a place to stand whatever the task (a policy that stands sees the same frame again).
        """
        if not 0 <= frame < len(self.yaws):
            raise ValueError(f"frame {frame} outside [0, {len(self.yaws)})")
        pose, executed = self.pose(frame), self.executed_command(frame)
        visible = [(refs, b, d) for o, b, d in self._visible(frame)
                   if (refs := references.object_references(self.world, o, pose))]
        out = []
        for k, command in enumerate(AtomicCommand):
            if command == executed:
                continue
            path = primitive_path(pose, command, self.scene.waypoint_spacing)
            if self.world.clearance(path).min() < ROBOT_RADIUS:
                continue  # that motion would collide here
            phrase = self._phrase(command, visible, pose, variant=frame + k)
            if phrase is not None:
                out.append(Counterfactual(command, phrase))
        return out

    def _phrase(self, command: AtomicCommand, visible: list, pose: np.ndarray, variant: int = 0) -> str | None:
        """The instruction a command starts, grounded in what is in view, task-level where it can be.

        The paper's VLM answers with instructions a person would give ("turn right at the orange table",
        "drive along the tables on the left"), not with the command's name: an object on the command's side
        is the goal of a turn or a veer ("move to the red chair"), an object ahead is passed on the side a veer
        goes ("move to the left of the pillar") or is the goal of going forward, and a structure running beside
        the robot is followed ("move along the glass wall on the left"). Only where nothing fits does the
        instruction fall back to the command itself; a stop with nothing in front of it is no instruction (None).
        `visible` holds (phrases, bearing, distance) per object in view; where an object or structure has several
        phrases ("the green bench", "the bench next to the pole"), `variant` picks one, as a VLM's wording varies.
        """
        def first(condition) -> str | None:
            return next((refs[variant % len(refs)] for refs, b, d in visible if condition(b, d)), None)

        if command in (AtomicCommand.TURN_LEFT, AtomicCommand.TURN_RIGHT):
            side = 1.0 if command == AtomicCommand.TURN_LEFT else -1.0
            ref = first(lambda b, d: side * b > TURN_BEARING and d < GOAL_RANGE)
            return f"move to {ref}" if ref else command.value
        if command in (AtomicCommand.ADJUST_LEFT, AtomicCommand.ADJUST_RIGHT):
            side, word = (1.0, "left") if command == AtomicCommand.ADJUST_LEFT else (-1.0, "right")
            ref = first(lambda b, d: VEER_BEARING < side * b <= TURN_BEARING and d < GOAL_RANGE)
            if ref:
                return f"move to {ref}"
            ref = first(lambda b, d: abs(b) <= VEER_BEARING and d < PASS_RANGE)
            if ref:
                return f"move to the {word} of {ref}"
            return self._structure_alongside(pose, lambda lateral: side * lateral > ALONG_NEAR, variant) or \
                f"veer slightly {word}"
        if command == AtomicCommand.GO_FORWARD:
            ref = first(lambda b, d: abs(b) <= VEER_BEARING and d < GOAL_RANGE)
            if ref:
                return f"move to {ref}"
            return self._structure_alongside(pose, lambda lateral: abs(lateral) <= ALONG_NEAR, variant) or \
                "go straight ahead"
        ref = first(lambda b, d: abs(b) < 0.5 and d < 1.5)
        return f"stop in front of {ref}" if ref else None

    def _structure_alongside(self, pose: np.ndarray, lateral_ok, variant: int = 0) -> str | None:
        """The instruction to follow a structure (with members: walls, windows, a hedge, rows of chairs) whose
        guide runs roughly along the robot's heading, at least 2 m on ahead, within ALONG_REACH sideways, at a
        lateral offset (> 0 left, metres) that `lateral_ok` accepts; else None."""
        for structure in self.world.structures:
            if not structure.members:
                continue  # a corridor is entered, not driven beside
            local = geometry.to_robot_frame(np.array(structure.guide), pose)
            a, b = local[:-1], local[1:]
            seg = b - a
            t = np.clip(np.einsum("ij,ij->i", -a, seg) / np.maximum(np.einsum("ij,ij->i", seg, seg), 1e-9), 0, 1)
            nearest = a + t[:, None] * seg
            k = int(np.argmin(np.linalg.norm(nearest, axis=1)))
            lateral = float(nearest[k, 1])
            parallel = abs(seg[k, 1]) < 0.5 * abs(seg[k, 0])
            if (np.hypot(*nearest[k]) <= ALONG_REACH and parallel and local[:, 0].max() >= 2.0
                    and lateral_ok(lateral)):
                names = references.structure_names(self.world, structure, lateral)
                return _follow(names[variant % len(names)])
        return None


def _follow(name: str) -> str:
    """"move along the glass wall on the left", "move between the rows of chairs"."""
    return f"move between {name}" if name.startswith("the rows of") else f"move along {name}"
