"""The oracle solves the tasks; blind baselines do not; a policy that ignores names fails with distractors."""

import json

import numpy as np
import pytest

from cast_jax.errors import InputError
from cast_jax.tabletop import planner
from cast_jax.tabletop.evaluation import (
    PolicyOutputError,
    check_action,
    main,
    markdown_table,
    run_evaluation,
    run_trial,
)
from cast_jax.tabletop.goals import Goal, describe
from cast_jax.tabletop.gripper import initial_state, step
from cast_jax.tabletop.policies import GuessingOraclePolicy, MeanActionPolicy, OraclePolicy, RandomPolicy
from cast_jax.tabletop.tasks import build_trial


def test_oracle_succeeds_and_blind_baselines_fail():
    oracle = run_evaluation(OraclePolicy(), trials=4, image_size=16, policy_name="oracle")
    assert oracle["overall"]["success_rate"] >= 0.9
    assert all(r["successes"] >= 3 for r in oracle["tasks"].values()), markdown_table(oracle)
    for blind in (RandomPolicy(), MeanActionPolicy(demos=10)):
        result = run_evaluation(blind, trials=1, image_size=16)
        assert result["overall"]["success_rate"] <= 0.1, markdown_table(result)
    assert "| **overall** |" in markdown_table(oracle)


def test_ignoring_the_names_fails_only_with_distractors():
    result = run_evaluation(GuessingOraclePolicy(), tasks=["pick/block", "put/block_in_bowl"], trials=8,
                            image_size=16)
    groups = result["groups"]
    assert groups["simple/clean"]["success_rate"] == groups["complex/clean"]["success_rate"] == 1.0
    assert groups["simple/distractors"]["success_rate"] <= 0.6
    assert groups["complex/distractors"]["success_rate"] <= 0.3


def test_oracle_follows_a_counterfactual_instruction():
    trial = build_trial("put/block_in_bowl/distractors", seed=0, index=0)
    other = Goal(trial.scene.objects[1].id, trial.scene.vessels[2].id)  # another object, another vessel
    oracle = OraclePolicy()
    oracle.reset(trial)
    state = initial_state(trial.scene, trial.start)
    for _ in range(trial.max_steps):
        oracle.observe(trial.scene, state)
        state = step(trial.scene, state, oracle(np.zeros((8, 8, 3), np.uint8), describe(trial.scene, other)))
    assert other.achieved(trial.scene, state) and not trial.goal.achieved(trial.scene, state)


def test_planner_runs_through_the_pick_and_place_phases():
    trial = build_trial("put/cup_on_plate/clean", seed=0, index=0)
    state, phases = initial_state(trial.scene, trial.start), []
    for _ in range(trial.max_steps):
        action, phase = planner.plan(trial.scene, state, trial.goal)
        if not phases or phases[-1] != phase:
            phases.append(phase)
        if phase == "done":
            break
        state = step(trial.scene, state, action)
    assert phases == ["approach", "descend", "grasp", "lift", "transport", "lower", "release", "retreat", "done"]


def test_policy_output_is_checked():
    with pytest.raises(PolicyOutputError, match="expected 7 finite numbers"):
        check_action(np.zeros(2), "t")
    with pytest.raises(PolicyOutputError, match="not numeric"):
        check_action("left", "t")
    with pytest.raises(PolicyOutputError, match="pick/block/clean step 0"):
        run_trial(lambda image, text: np.zeros(3), build_trial("pick/block/clean", 0, 0), image_size=16)


def test_command_line_writes_results(tmp_path, capsys):
    results = main(["--policy=oracle", "--tasks=pick/cup/distractors", "--trials=2", "--image_size=16",
                    f"--out={tmp_path / 'eval'}"])
    assert results["overall"] == {"successes": 2, "trials": 2, "success_rate": 1.0}
    assert json.loads((tmp_path / "eval" / "results.json").read_text())["overall"] == results["overall"]
    assert (tmp_path / "eval" / "results.md").read_text() == capsys.readouterr().out
    with pytest.raises(InputError, match="unknown task 'fly'"):
        main(["--tasks=fly"])
