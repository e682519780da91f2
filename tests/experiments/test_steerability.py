"""python -m cast_jax.experiments.steerability: its arguments, the folder guard, and (slow) the whole experiment at
the tiny scale with every arm, then a rerun that resumes and redoes nothing."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from cast_jax import cli
from cast_jax.experiments import arms, scales, steerability


def _settings(tmp_path: Path, *extra: str) -> dict:
    return steerability.settings_of(steerability.parse_args([f"--out={tmp_path / 'x'}", *extra]))


@pytest.mark.parametrize(("argv", "message"), [
    ([], r"--out=DIR is required"),
    (["--out=x", "--seeds=0"], r"--seeds=0: expected a positive whole number"),
    (["--out=x", "--trials=two"], r"--trials=two: expected a positive whole number"),
    (["--out=x", "--scale=huge"], r"--scale=huge: unknown scale; expected one of tiny, demo, sim"),
    (["--out=x", "--arms=cast,best"], r"--arms: unknown arm 'best'"),
    (["--out=x", "--verbose"], r"unknown argument '--verbose'"),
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
        "oracle", "noisy_oracle_60_70", "planner_actions"]


def test_every_scale_defines_a_nav_config_the_trainer_accepts():
    for scale in scales.SCALES.values():
        config = scales.nav_config(scale)
        assert config.num_steps > 0
    assert scales.nav_config(scales.SCALES["sim"]).model.vision.image_size == 64


def test_the_folder_guard(tmp_path: Path):
    settings = _settings(tmp_path)
    assert steerability.check_folder(tmp_path / "new", settings) is False
    (tmp_path / "empty").mkdir()
    assert steerability.check_folder(tmp_path / "empty", settings) is False
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "notes.txt").write_text("mine")
    with pytest.raises(steerability.ExperimentFolderError, match=r"holds files but no experiment.json"):
        steerability.check_folder(tmp_path / "other", settings)
    done = tmp_path / "done"
    done.mkdir()
    (done / steerability.EXPERIMENT).write_text(json.dumps(settings))
    assert steerability.check_folder(done, settings) is True
    with pytest.raises(steerability.ExperimentFolderError, match=r"differing keys: trials; trials: 1 there, 3 now"):
        steerability.check_folder(done, _settings(tmp_path, "--trials=3"))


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
        assert (out / "seed0" / name / "metrics.jsonl").is_file()  # an ordinary trainer workdir
    assert results["arms"]["hierarchical"]["diagnostics"] == {}
    text = (out / "results.md").read_text()
    assert "| **cast - standard** |" in text and "## Offline diagnostics" in text
    assert (out / "results.png").stat().st_size > 0
    stages = set(results["stages"]["0"])
    assert {"explore", "atomic", "augment_augmented", "augment_augmented_acc60_70", "augment_augmented_planner",
            "train_cast", "eval_hierarchical"} <= stages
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
