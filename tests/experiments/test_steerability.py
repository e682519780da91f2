"""python -m cast_jax.experiments.steerability: its arguments, the folder guard, and (slow) the whole experiment at
the tiny scale with every arm, then a rerun that resumes and redoes nothing."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from cast_jax import cli
from cast_jax.experiments import arms, scales, steerability


@pytest.mark.parametrize(("argv", "message"), [  # the arguments both commands share: tests/experiments/test_runs.py
    (["--out=x", "--scale=huge"], r"--scale=huge: unknown scale; expected one of tiny, demo, sim"),
    (["--out=x", "--arms=cast,best"], r"--arms: unknown arm 'best'"),
])
def test_bad_arguments_are_usage_errors(argv, message):
    with pytest.raises(cli.UsageError, match=message):
        steerability.parse_args(argv)


def test_arms_parse_in_a_fixed_order():
    assert arms.parse_arms("cast,standard") == ("standard", "cast")
    assert arms.parse_arms("default") == arms.DEFAULT
    assert set(arms.parse_arms("all")) == {*arms.DEFAULT, *arms.ABLATIONS} == set(arms.ARMS)
    # Each augmentation runs once, however many arms read it.
    assert [a.name for a in arms.augmentations(arms.parse_arms("all"))] == [
        "oracle", "noisy_oracle_60_70", "planner_actions"]  # planner_demos reads no augmentation


def test_every_scale_defines_a_nav_config_the_trainer_accepts():
    for scale in scales.SCALES.values():
        config = scales.nav_config(scale)
        assert config.num_steps > 0
    assert scales.nav_config(scales.SCALES["sim"]).model.vision.image_size == 64


@pytest.mark.slow
def test_the_tiny_experiment_end_to_end_then_resumed(tmp_path: Path, capsys: pytest.CaptureFixture):
    out = tmp_path / "exp"
    argv = [f"--out={out}", "--scale=tiny", "--seeds=1", "--arms=all"]
    assert cli.run(steerability.main, argv) == 0
    results = json.loads((out / "results.json").read_text())
    assert list(results["arms"]) == list(arms.ARMS)  # every arm, baselines and ablations included
    tasks = len(scales.SCALES["tiny"].tasks)
    for name, arm in results["arms"].items():
        assert arm["overall"]["trials"] == tasks, name
        assert set(arm["tasks"]) == set(scales.SCALES["tiny"].tasks)
    assert results["arms"]["oracle"]["overall"]["successes"] == tasks  # the planner solves every task
    assert set(results["difference"]) >= {"overall", "object"}
    for name in ("standard", "cast", "cast_no_atomic", "cast_acc60_70", "cast_planner_actions"):
        arm = results["arms"][name]
        assert arm["information_bound_bits"]["0"] is not None and arm["diagnostics"]["0"]["val/steer/all"] >= 0
        assert 0 <= arm["diagnostics"]["0"]["grounding/accuracy"] <= 1  # the probe, beside eval/results.json
        assert json.loads((out / "seed0" / name / "eval" / "grounding.json").read_text())["probes"] > 0
        assert (out / "seed0" / name / "metrics.jsonl").is_file()  # an ordinary trainer workdir
    demos = results["arms"]["planner_demos"]  # trained on the planner's demonstrations, probed like the others
    assert demos["information_bound_bits"] is None and demos["diagnostics"]["0"]["val/steer/all"] >= 0
    assert (out / "seed0" / "planner_demos" / "tfds" / "sim_demos").is_dir()
    assert results["arms"]["hierarchical"]["diagnostics"] == {} == results["arms"]["forward"]["diagnostics"]
    text = (out / "results.md").read_text()
    assert "| **cast - standard** |" in text and "## Offline diagnostics" in text
    assert (out / "results.png").stat().st_size > 0
    stages = set(results["stages"]["0"])
    assert {"explore", "atomic", "augment_augmented", "augment_augmented_acc60_70", "augment_augmented_planner",
            "demonstrations", "train_cast", "train_planner_demos", "eval_hierarchical"} <= stages
    capsys.readouterr()

    assert cli.run(steerability.main, argv) == 0  # resumes: every stage is found done
    log = capsys.readouterr().out
    assert "resuming the steerability experiment" in log and "done before" in log
    assert not [line for line in log.splitlines() if line.endswith(" ...")]  # no stage started again
    again = json.loads((out / "results.json").read_text())
    assert {k: v for k, v in again.items() if k != "wall_seconds"} == {
        k: v for k, v in results.items() if k != "wall_seconds"}

    assert cli.run(steerability.main, [*argv, "--trials=2"]) == 2  # other settings: refused before any work
    assert "differing keys: trials" in capsys.readouterr().err
