import json

import numpy as np
import pytest

from cast_jax import evaluate
from cast_jax.sim.evaluation import STOP_STEPS, PolicyOutputError, run_evaluation, run_trial, start_poses
from cast_jax.sim.policies import ForwardPolicy, OraclePolicy, RandomPolicy, TrialStart
from cast_jax.sim.render import Renderer
from cast_jax.sim.tasks import CATEGORIES, TASKS, build_benchmark_task, select_tasks

FAST = ["office/chair", "kitchen/left_of_pillar", "park/hedge"]


def test_suite_shape():
    assert len(TASKS) >= 27
    for kind in ("office", "kitchen", "park"):
        cats = [t.category for t in TASKS.values() if t.kind == kind]
        assert {c: cats.count(c) for c in CATEGORIES} == {c: 3 for c in CATEGORIES}
    assert select_tasks(["park", "park/hedge"]) == [n for n in TASKS if n.startswith("park/")]
    assert len(select_tasks(["continuous"])) == 9


def test_tasks_are_seeded_and_refer_to_their_world():
    a, b = build_benchmark_task("office/chair", 0), build_benchmark_task("office/chair", 0)
    assert a == b
    target = a.world.object(a.rule.target)
    assert a.instruction == f"move to the {target.colour} chair"
    assert build_benchmark_task("office/chair", 1).world != a.world


def test_oracle_succeeds_and_baselines_do_not(tmp_path):
    oracle = run_evaluation(OraclePolicy(), tmp_path / "oracle", tasks=FAST, trials=2,
                            progress=False)
    assert oracle["overall"]["success_rate"] == 1.0
    assert {p.name for p in (tmp_path / "oracle").iterdir()} == {"maps", "results.json",
                                                                 "results.md"}
    assert len(list((tmp_path / "oracle" / "maps").glob("*.png"))) == len(FAST)
    assert json.loads((tmp_path / "oracle" / "results.json").read_text())["overall"] == oracle[
        "overall"]
    assert "| office/chair | object |" in (tmp_path / "oracle" / "results.md").read_text()
    forward = run_evaluation(ForwardPolicy(), None, tasks=FAST, trials=2, progress=False)
    assert forward["overall"]["success_rate"] == 0.0


def test_evaluation_is_deterministic():
    a = run_evaluation(RandomPolicy(), None, tasks=FAST[:2], trials=2, seed=3, progress=False)
    b = run_evaluation(RandomPolicy(), None, tasks=FAST[:2], trials=2, seed=3, progress=False)
    assert a == b
    c = run_evaluation(RandomPolicy(), None, tasks=FAST[:2], trials=2, seed=4, progress=False)
    assert c["tasks"]["office/chair"]["runs"] != a["tasks"]["office/chair"]["runs"]


@pytest.mark.parametrize(
    ("output", "match"),
    [(np.zeros((8, 3)), r"shape \(8, 3\)"), (np.zeros(16), r"shape \(16,\)"),
     (np.full((8, 2), np.nan), "non-finite"), ("left", "not numeric")],
)
def test_bad_policy_output(output, match):
    with pytest.raises(PolicyOutputError, match=match):
        run_evaluation(lambda image, text: output, None, tasks=["office/chair"], trials=1,
                       progress=False)


def test_policy_sees_image_and_instruction():
    seen = []

    def policy(image, instruction):
        seen.append((image.shape, image.dtype, instruction))
        return np.zeros((8, 2))

    run_evaluation(policy, None, tasks=["park/bench"], trials=1, image_size=48, progress=False)
    assert seen[0][:2] == ((48, 48, 3), np.uint8)
    assert seen[0][2].startswith("move to the ") and seen[0][2].endswith(" bench")
    assert len(seen) == STOP_STEPS  # a robot that never moves has stopped after STOP_STEPS


class RecordingContextPolicy:
    """Takes `context` frames; records every call's frames, mask and instruction; drives a gentle arc."""

    def __init__(self, context: int, steps: int = 10):
        self.context, self.steps, self.calls, self.resets = context, steps, [], 0

    def reset(self, trial: TrialStart) -> None:
        self.resets += 1
        self.calls = []

    def __call__(self, frames, instruction, image_mask):
        self.calls.append((np.array(frames), np.array(image_mask), instruction))
        if len(self.calls) > self.steps:
            return np.zeros((8, 2))
        heading = 0.1 * (np.arange(8) + 0.5)
        return np.stack([np.cos(heading), np.sin(heading)], -1)


@pytest.mark.parametrize("context", [2, 3, 5])
def test_a_context_policy_gets_the_last_frames_oldest_first(context):
    task = build_benchmark_task("office/chair", 0)
    renderer = Renderer(task.world, 32)
    policy = RecordingContextPolicy(context)
    trial = run_trial(policy, task, start_poses(task, 1, 0)[0], seed=1, renderer=renderer)
    assert policy.resets == 1 and len(policy.calls) == len(trial.poses) - 1 > policy.steps
    for k, (frames, mask, instruction) in enumerate(policy.calls):
        assert frames.shape == (context, 32, 32, 3) and frames.dtype == np.uint8
        assert mask.shape == (context,) and mask.dtype == bool and instruction == task.instruction
        # Call k sees the frames of poses k-C+1..k (poses[k] is where the robot was at call k); the
        # ones before the trial's first are copies of the first frame under a False mask.
        for j, index in enumerate(range(k - context + 1, k + 1)):
            np.testing.assert_array_equal(frames[j], renderer.render(trial.poses[max(index, 0)]))
            assert mask[j] == (index >= 0)
    assert not (policy.calls[1][0][-1] == policy.calls[1][0][-2]).all()  # the robot moved: frames differ
    first, second = policy.calls[0][1], policy.calls[1][1]
    assert first.tolist() == [False] * (context - 1) + [True]
    assert second.tolist() == [False] * (context - 2) + [True, True]
    assert all(mask.all() for _, mask, _ in policy.calls[context - 1:])


def test_a_context_policy_starts_every_trial_afresh():
    seen = []

    class StandStill:  # no reset hook: the runner alone restarts the history
        context = 3

        def __call__(self, frames, instruction, image_mask):
            seen.append(image_mask.tolist())
            return np.zeros((8, 2))

    run_evaluation(StandStill(), None, tasks=["park/bench"], trials=2, image_size=16, progress=False)
    one_trial = [[False, False, True], [False, True, True]] + [[True, True, True]] * (STOP_STEPS - 2)
    assert seen == one_trial * 2


def test_context_one_and_no_context_are_the_single_frame_interface():
    shapes = []

    class One:
        context = 1

        def __call__(self, image, instruction):
            shapes.append(image.shape)
            return np.zeros((8, 2))

    run_evaluation(One(), None, tasks=["park/bench"], trials=1, image_size=24, progress=False)
    assert shapes == [(24, 24, 3)] * STOP_STEPS


@pytest.mark.parametrize("context", [0, -1, 2.0, "3", True])
def test_a_bad_context_is_a_clear_error(context):
    class Bad:
        def __call__(self, image, instruction):
            return np.zeros((8, 2))

    bad = Bad()
    bad.context = context
    with pytest.raises(ValueError, match=r"policy.context must be an int >= 1"):
        run_evaluation(bad, None, tasks=["park/bench"], trials=1, image_size=16, progress=False)


def test_bad_input_errors(tmp_path):
    with pytest.raises(ValueError, match="unknown task 'office/nothing'"):
        run_evaluation(ForwardPolicy(), None, tasks=["office/nothing"])
    (tmp_path / "old.json").write_text("{}")
    with pytest.raises(FileExistsError, match="not empty"):
        run_evaluation(ForwardPolicy(), tmp_path, tasks=FAST[:1], trials=1, progress=False)
    assert [p.name for p in tmp_path.iterdir()] == ["old.json"]
    with pytest.raises(ValueError, match="unknown policy 'nonsense'"):
        evaluate.resolve_policy("nonsense")


def test_a_folder_without_a_run_is_a_clear_error(tmp_path):
    with pytest.raises(FileNotFoundError, match=r"no checkpoint in .*train with `python -m cast_jax.train"):
        evaluate.resolve_policy(str(tmp_path))


def test_cli(tmp_path, capsys):
    results = evaluate.main(["--policy=forward", f"--out={tmp_path / 'out'}",
                             "--tasks=office/chair", "--trials=1"])
    assert results["overall"]["trials"] == 1
    assert "office/chair" in capsys.readouterr().out


@pytest.mark.slow
def test_full_benchmark_oracle_and_baselines():
    oracle = run_evaluation(OraclePolicy(), None, trials=3, progress=False)
    assert oracle["overall"]["success_rate"] >= 0.9
    assert all(c["success_rate"] >= 0.9 for c in oracle["categories"].values())
    for baseline in (ForwardPolicy(), RandomPolicy()):
        result = run_evaluation(baseline, None, trials=3, progress=False)
        assert result["overall"]["success_rate"] <= 0.2
