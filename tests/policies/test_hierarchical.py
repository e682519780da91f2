"""The pi_a + planning baseline: the privileged command chooser, its wiring to the atomic policy, the benchmark
end to end with a tiny trained atomic policy, and the evaluate CLI's hierarchical:ATOMIC_WORKDIR."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from cast_jax import evaluate
from cast_jax.atomic_commands import ATOMIC_COMMANDS, AtomicCommand
from cast_jax.policies import CommandOracle, HierarchicalPolicy, RunNotFoundError
from cast_jax.policies import checkpoint as checkpoint_lib
from cast_jax.policies.hierarchical import command_for_chunk
from cast_jax.sim.evaluation import run_evaluation
from cast_jax.sim.policies import TrialStart
from cast_jax.sim.tasks import BenchmarkTask, Rule
from cast_jax.sim.world import SceneObject, Wall, World

TASKS = ["park/bench", "office/chair"]


def room() -> World:
    """A 10 m x 6 m empty room with a bin at (5, 0) and a chair at (5, 2); the start looks along +x."""
    walls = (Wall("wall_s", (-1.0, -3.0), (9.0, -3.0), "white wall"),
             Wall("wall_e", (9.0, -3.0), (9.0, 3.0), "grey wall"),
             Wall("wall_n", (9.0, 3.0), (-1.0, 3.0), "glass wall"),
             Wall("wall_w", (-1.0, 3.0), (-1.0, -3.0), "grey wall"))
    objects = (SceneObject("bin", "garbage bin", "blue", 5.0, 0.0, 0.0, "circle", (0.25,), 0.8),
               SceneObject("chair", "chair", "red", 5.0, 2.0, 0.0, "box", (0.25, 0.25), 0.9))
    return World("office", 0, walls, objects, (), (0.0, 0.0, 0.0), (-1.0, -3.0, 9.0, 3.0),
                 {"bin": "bin", "chair": "chair"})


def chooser_at(target: str, pose: tuple[float, float, float]) -> CommandOracle:
    task = BenchmarkTask("room/reach", "object", f"move to the {target}", room(), Rule("reached", target), 100)
    chooser = CommandOracle()
    chooser.reset(TrialStart(task, np.array(pose), 0))
    chooser.observe_pose(np.array(pose))
    return chooser


@pytest.mark.parametrize(("target", "pose", "expected"), [
    ("bin", (0.0, 0.0, 0.0), AtomicCommand.GO_FORWARD),  # straight ahead
    ("chair", (6.5, 1.0, 0.0), AtomicCommand.TURN_LEFT),  # behind, on the left
    ("chair", (6.5, 3.0 - 0.5, -2.6), AtomicCommand.TURN_RIGHT),  # behind, on the right (facing away)
    ("bin", (0.0, 0.0, -0.3), AtomicCommand.ADJUST_LEFT),  # ahead, a little to the left
    ("bin", (0.0, 0.0, 0.3), AtomicCommand.ADJUST_RIGHT),  # ahead, a little to the right
    ("bin", (4.45, 0.0, 0.0), AtomicCommand.STOP),  # 0.2 m from the bin's footprint: at the goal
])
def test_the_chooser_follows_the_route(target, pose, expected):
    assert chooser_at(target, pose).command() == expected


def test_stop_only_at_the_goal():
    chooser = chooser_at("bin", (2.0, 0.0, 0.0))
    for x in np.arange(2.0, 4.01, 0.2):  # up to the route's last 0.5 m, which the bands alone read as "stop"
        chooser.observe_pose(np.array([x, 0.0, 0.0]))
        assert chooser.command() == AtomicCommand.GO_FORWARD, x
    assert 0.2 < chooser._route.distance_to_goal() < 0.5
    chooser.observe_pose(np.array([4.4, 0.05, 0.0]))
    assert chooser.command() == AtomicCommand.STOP


def arc(total_turn: float, speed: float = 1.0, horizon: int = 8) -> np.ndarray:
    heading = total_turn * (np.arange(horizon) + 0.5) / horizon
    return speed * np.stack([np.cos(heading), np.sin(heading)], -1)


@pytest.mark.parametrize(("chunk", "expected"), [
    (arc(0.0), AtomicCommand.GO_FORWARD),
    (arc(0.3), AtomicCommand.ADJUST_LEFT), (arc(-0.3), AtomicCommand.ADJUST_RIGHT),
    (arc(1.6), AtomicCommand.TURN_LEFT), (arc(-3.0), AtomicCommand.TURN_RIGHT),
    (arc(0.6 * 8 / 7.5), AtomicCommand.ADJUST_LEFT),  # heading 0.6: between the bands, adjust is nearer
    (arc(-0.8 * 8 / 7.5), AtomicCommand.TURN_RIGHT),  # heading -0.8: turn is nearer
    (np.concatenate([arc(0.0, horizon=1), np.zeros((7, 2))]), AtomicCommand.GO_FORWARD),  # the route's end
])
def test_command_for_chunk_uses_the_decomposition_bands(chunk, expected):
    assert command_for_chunk(chunk) == expected


@dataclasses.dataclass
class FakeConfig:
    context: int = 3
    horizon: int = 8
    input_size: tuple[int, int] = (16, 16)


class FakeAtomic:
    """Records what the hierarchical policy asks the atomic policy; answers each command's canonical arc."""

    def __init__(self, context: int = 3):
        self.config, self.calls = FakeConfig(context), []

    def sample(self, images, commands, seed, image_mask=None):
        self.calls.append((np.array(images), list(commands), seed, None if image_mask is None else image_mask.copy()))
        turn = {"turn left": 1.6, "turn right": -1.6, "adjust left": 0.3, "adjust right": -0.3}.get(commands[0], 0.0)
        return (arc(turn) * (commands[0] != "stop"))[None].astype(np.float32)


def test_the_atomic_policy_gets_the_command_the_frames_and_their_mask():
    atomic = FakeAtomic(context=3)
    policy = HierarchicalPolicy(atomic)
    assert policy.context == 3
    results = run_evaluation(policy, None, tasks=["park/bench"], trials=1, image_size=32, progress=False)
    assert results["overall"]["trials"] == 1
    assert len(atomic.calls) == len(policy.commands) > 3
    for (images, commands, _, mask), command in zip(atomic.calls, policy.commands, strict=True):
        assert images.shape == (1, 3, 16, 16, 3) and images.dtype == np.uint8  # resized to the input size
        assert commands == [command.value] and command.value in ATOMIC_COMMANDS
        assert mask.shape == (1, 3)
    assert [c[3][0].tolist() for c in atomic.calls[:3]] == [[False, False, True], [False, True, True], [True] * 3]
    np.testing.assert_array_equal(atomic.calls[0][0][0, 0], atomic.calls[0][0][0, 2])  # the first frame repeated
    assert len({c[2] for c in atomic.calls}) == len(atomic.calls)  # a fresh seed per call
    again = FakeAtomic(context=3)
    run_evaluation(HierarchicalPolicy(again), None, tasks=["park/bench"], trials=1, image_size=32, progress=False)
    assert [c[2] for c in again.calls] == [c[2] for c in atomic.calls]  # ... and the same ones in the same trial


def test_a_single_frame_atomic_policy_gets_one_frame():
    atomic = FakeAtomic(context=1)
    run_evaluation(HierarchicalPolicy(atomic), None, tasks=["park/bench"], trials=1, image_size=16, progress=False)
    assert atomic.calls[0][0].shape == (1, 1, 16, 16, 3) and atomic.calls[0][3].tolist() == [[True]]


def test_the_benchmark_runs_end_to_end_with_a_trained_atomic_policy(atomic_run):
    policy = HierarchicalPolicy.load(atomic_run)
    assert policy.context == policy.atomic.config.context == 2
    first = run_evaluation(policy, None, tasks=TASKS, trials=1, image_size=32, progress=False)
    commands = list(policy.commands)
    assert set(first["tasks"]) == set(TASKS) and first["overall"]["trials"] == 2
    assert commands and {c.value for c in commands} <= set(ATOMIC_COMMANDS)
    second = run_evaluation(HierarchicalPolicy.load(atomic_run), None, tasks=TASKS, trials=1, image_size=32,
                            progress=False)
    assert second == first  # seeded by the trials: equal evaluations give equal results


def test_the_cli_runs_the_hierarchical_baseline(atomic_run, tmp_path, capsys):
    results = evaluate.main([f"--policy=hierarchical:{atomic_run}", f"--out={tmp_path / 'out'}",
                             "--tasks=park/bench", "--trials=1", "--image_size=48"])
    assert results["policy"] == f"hierarchical:{atomic_run}" and results["overall"]["trials"] == 1
    assert (tmp_path / "out" / "results.json").is_file()
    assert "park/bench" in capsys.readouterr().out


def test_bad_hierarchical_input_is_a_clear_error(tmp_path, monkeypatch):
    usage = r"--policy=hierarchical:ATOMIC_WORKDIR takes the workdir of an atomic-policy run"
    with pytest.raises(evaluate.UnknownPolicyError, match=usage + r".*no workdir given"):
        evaluate.resolve_policy("hierarchical:")
    with pytest.raises(evaluate.UnknownPolicyError, match=usage + r".*no such folder"):
        evaluate.resolve_policy(f"hierarchical:{tmp_path / 'missing'}")
    (tmp_path / "file").write_text("")
    with pytest.raises(evaluate.UnknownPolicyError, match=usage + r".*a file, not a folder"):
        evaluate.resolve_policy(f"hierarchical:{tmp_path / 'file'}")
    with pytest.raises(RunNotFoundError, match=usage + r".*no checkpoint in"):
        evaluate.resolve_policy(f"hierarchical:{tmp_path}")
    vla = checkpoint_lib.RunCheckpoint(str(tmp_path), 5, {"task": "cast_jax.tasks.vla.VLATask"}, {"policy": "vla"})
    monkeypatch.setattr(checkpoint_lib, "open_run", lambda workdir, step=None: vla)
    with pytest.raises(RunNotFoundError, match=usage + r".*not an atomic-policy run \(it trained cast_jax.tasks.vla"):
        evaluate.resolve_policy(f"hierarchical:{tmp_path}")
    from cast_jax import cli

    assert cli.run(evaluate.main, ["--policy=hierarchical:", f"--out={tmp_path / 'o'}"]) == 2
    assert not Path(tmp_path / "o").exists()
