"""The grounding probe: does a policy go to the object an instruction names, or where the name alone points?

Every object task of the benchmark names one of a pair of same-kind objects by its colour ("move to the red
couch" of a red and a green one, left and right of the room). From poses on the way from the world's start
towards the pair (and 1 m to either side), facing its midpoint with both objects in view, the probe asks for
each of the two and scores a chunk as correct when it heads nearer the named object's bearing than the other's.
Chance is 50%. `same_side` is the share of poses where both names head to the same side: the colour word made
no difference there (1 for a policy that ignores the instruction). A policy that takes a fixed direction from
each name, whatever the image ("the red couch: turn right"), is right where the layout happens to agree, about
half the time over worlds. Both objects must be seen (`scene.sightings`: in range, not behind a wall); another
object may still hide part of one of the pair.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np

from cast_jax.sim.constants import CAMERA_FOV
from cast_jax.sim.policies import ActFn, policy_context
from cast_jax.sim.render import Renderer
from cast_jax.sim.scene import sightings
from cast_jax.sim.tasks import build_benchmark_task, select_tasks
from cast_jax.sim.world import SceneObject, World

FRACTIONS = (0.0, 0.3, 0.55)  # of the way from the world's start to the pair's midpoint
OFFSETS = (-1.0, 0.0, 1.0)  # metres sideways of that line
MARGIN = np.radians(8.0)  # both objects this far inside the field of view's edges
MIN_SEPARATION = np.radians(10.0)  # and this far apart in bearing


@dataclasses.dataclass(frozen=True)
class Probe:
    """One pose of one task's world and the pair of objects seen from it."""

    task: str
    world: World  # the task's, at the benchmark seed
    pose: np.ndarray  # (x, y, yaw)
    names: tuple[str, str]  # the two instructions
    bearings: tuple[float, float]  # radians in the robot frame, left positive


def bearing(pose: np.ndarray, point: np.ndarray) -> float:
    """The direction of a world point from a pose, radians in (-pi, pi], left positive."""
    d = np.asarray(point, float) - pose[:2]
    return float(np.angle(np.exp(1j * (np.arctan2(d[1], d[0]) - pose[2]))))


def pair_in_view(bearings: tuple[float, float]) -> bool:
    """Whether both objects of a pair, at these bearings (radians), are MARGIN inside the field of view and
    MIN_SEPARATION apart."""
    return max(map(abs, bearings)) <= CAMERA_FOV / 2 - MARGIN and abs(bearings[0] - bearings[1]) >= MIN_SEPARATION


def pair_visible(world: World, pose: np.ndarray, a: SceneObject, b: SceneObject) -> tuple[float, float] | None:
    """The bearings (radians) of a and b from pose where both are in view (`pair_in_view`) and seen
    (`scene.sightings`: within range, not behind a wall); else None."""
    angles = (bearing(pose, a.position), bearing(pose, b.position))
    if not pair_in_view(angles):
        return None
    seen = {s.id for s in sightings(world, pose)}
    return angles if a.id in seen and b.id in seen else None


def chunk_bearing(chunk: np.ndarray) -> float:
    """The direction of a chunk's end point (the sum of its per-step deltas), robot frame."""
    end = np.asarray(chunk, float).reshape(-1, 2).sum(0)
    return float(np.arctan2(end[1], end[0]))


def probes(seed: int = 0, fractions: Sequence[float] = FRACTIONS, offsets: Sequence[float] = OFFSETS) -> list[Probe]:
    """The probe poses of every object task (benchmark seed `seed`) where both objects of its pair are in view."""
    found = []
    for name in select_tasks(["object"]):
        task = build_benchmark_task(name, seed)
        world, rule = task.world, task.rule
        target = world.object(rule.target)
        pair = [o for o in world.objects if o.kind == target.kind and o.id != target.id and o.colour != target.colour]
        if len(pair) != 1:  # not a coloured-pair task ("move to the person")
            continue
        a, b = target, pair[0]
        midpoint = (np.array([a.x, a.y]) + np.array([b.x, b.y])) / 2
        start = np.array(world.start[:2], float)
        line = (midpoint - start) / np.linalg.norm(midpoint - start)
        for f, offset in ((f, o) for f in fractions for o in offsets):
            xy = start + f * (midpoint - start) + offset * np.array([-line[1], line[0]])
            d = midpoint - xy
            pose = np.array([*xy, np.arctan2(d[1], d[0])])
            if world.collisions(pose[None, :2])[0] is not None:
                continue
            angles = pair_visible(world, pose, a, b)
            if angles is None:
                continue
            kind = target.kind.replace("_", " ")
            found.append(Probe(name, world, pose,
                               (f"move to the {a.colour} {kind}", f"move to the {b.colour} {kind}"), angles))
    return found


def run_probe(policy: ActFn, seed: int = 0, image_size: int = 128,
              fractions: Sequence[float] = FRACTIONS) -> dict:
    """{"probes", "accuracy" (chunks heading nearer the named object, chance 0.5), "both_correct" (poses where
    both names are answered right), "same_side" (poses where both names head to the same side), "tasks":
    {task: {"accuracy", "probes"}}, "rows": per pose and name, the chunk's bearing and the objects'}."""
    if policy_context(policy) > 1:
        raise ValueError("the grounding probe asks single-frame policies (a context policy needs a trial's history)")
    rows, per_pose = [], []
    renderers: dict[str, Renderer] = {}
    for probe in probes(seed, fractions):
        if probe.task not in renderers:
            renderers[probe.task] = Renderer(probe.world, image_size)
        image = renderers[probe.task].render(probe.pose)
        correct = []
        for i, name in enumerate(probe.names):
            got = chunk_bearing(policy(image, name))
            mine, other = probe.bearings[i], probe.bearings[1 - i]
            ok = abs(got - mine) < abs(got - other)
            correct.append(ok)
            rows.append({"task": probe.task, "pose": [round(float(v), 3) for v in probe.pose], "instruction": name,
                         "chunk_bearing_deg": round(np.degrees(got), 1),
                         "named_bearing_deg": round(np.degrees(mine), 1),
                         "other_bearing_deg": round(np.degrees(other), 1), "correct": bool(ok)})
        per_pose.append((probe.task, correct))
    if not per_pose:
        raise ValueError(f"no probe pose has both objects of a pair in view (benchmark seed {seed})")
    tasks = {}
    for task in dict.fromkeys(t for t, _ in per_pose):
        answers = [c for t, cs in per_pose if t == task for c in cs]
        tasks[task] = {"accuracy": round(float(np.mean(answers)), 4), "probes": len(answers)}
    flat = [c for _, cs in per_pose for c in cs]
    return {"probes": len(flat), "accuracy": round(float(np.mean(flat)), 4),
            "both_correct": round(float(np.mean([all(cs) for _, cs in per_pose])), 4),
            "same_side": round(float(np.mean([cs[0] != cs[1] for _, cs in per_pose])), 4),
            "tasks": tasks, "rows": rows}
