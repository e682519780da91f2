"""cast_jax.sim.grounding: the probe poses see both objects of a coloured pair, and the score tells a policy that
heads for the named object from one that goes where the name alone (or nothing) points."""

from __future__ import annotations

import json

import numpy as np
import pytest

from cast_jax import evaluate
from cast_jax.sim import grounding
from cast_jax.sim.constants import CAMERA_FOV
from cast_jax.sim.policies import ForwardPolicy
from cast_jax.sim.scene import sightings
from cast_jax.sim.tasks import build_benchmark_task


@pytest.mark.parametrize("seed", [0, 1])
def test_every_probe_sees_a_coloured_pair_and_names_each(seed: int):
    found = grounding.probes(seed)
    assert len({p.task for p in found}) >= 2 and len(found) >= 6
    for probe in found:
        world = build_benchmark_task(probe.task, seed).world
        assert world.collisions(probe.pose[None, :2])[0] is None
        for name, angle in zip(probe.names, probe.bearings, strict=True):
            (obj,) = [o for o in world.objects if name == f"move to the {o.colour} {o.kind.replace('_', ' ')}"]
            assert angle == pytest.approx(grounding.bearing(probe.pose, (obj.x, obj.y)))
            assert abs(angle) < CAMERA_FOV / 2
            assert obj.id in {s.id for s in sightings(world, probe.pose)}
        assert probe.names[0] != probe.names[1] and abs(probe.bearings[0] - probe.bearings[1]) > np.radians(10)


def test_bearings_are_left_positive():
    pose = np.array([1.0, 1.0, np.pi / 2])  # facing +y
    assert grounding.bearing(pose, (0.0, 2.0)) == pytest.approx(np.pi / 4)  # ahead and to the left
    assert grounding.chunk_bearing(np.array([[1.0, 0.0], [0.0, -1.0]])) == pytest.approx(-np.pi / 4)


class _Told:
    """Heads for the named object (told=True) or the other one, knowing the probes' order: a scoring check."""

    def __init__(self, seed: int, told: bool) -> None:
        self.answers = iter([p.bearings[i if told else 1 - i] for p in grounding.probes(seed) for i in (0, 1)])

    def __call__(self, image: np.ndarray, instruction: str) -> np.ndarray:
        angle = next(self.answers)
        return np.tile([np.cos(angle), np.sin(angle)], (8, 1))


def test_the_score_separates_grounded_swapped_and_name_blind_policies():
    right = grounding.run_probe(_Told(0, told=True), seed=0, image_size=32)
    assert (right["accuracy"], right["both_correct"], right["same_side"]) == (1.0, 1.0, 0.0)
    assert all(r["correct"] for r in right["rows"]) and len(right["rows"]) == right["probes"]
    wrong = grounding.run_probe(_Told(0, told=False), seed=0, image_size=32)
    assert (wrong["accuracy"], wrong["both_correct"], wrong["same_side"]) == (0.0, 0.0, 0.0)
    blind = grounding.run_probe(ForwardPolicy(), seed=0, image_size=32)  # same answer for both names
    assert (blind["accuracy"], blind["same_side"]) == (0.5, 1.0)
    assert sum(t["probes"] for t in blind["tasks"].values()) == blind["probes"]


def test_the_cli_writes_the_probe_beside_the_results(tmp_path, capsys):
    results = evaluate.main(["--policy=forward", f"--out={tmp_path / 'out'}", "--tasks=office/chair", "--trials=1",
                             "--image_size=32", "--grounding"])
    assert results["grounding"]["accuracy"] == 0.5
    written = json.loads((tmp_path / "out" / "grounding.json").read_text())
    assert written["probes"] == results["grounding"]["probes"] and written["rows"]
    assert "grounding probe: 50% of" in capsys.readouterr().out
