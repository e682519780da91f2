"""Stage 8: the information bound's estimator (properties) and the report it feeds: MI numbers before and
after augmentation, the branch pictures, and the same bytes when the report is written again."""

from __future__ import annotations

import hashlib
import json
import math
import random
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cast_jax import cli
from cast_jax.augment.__main__ import main
from cast_jax.augment.information import Sample, bound, conditional_entropy, episode_samples, instruction_key

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"

observations = st.integers(0, 4)
instructions = st.sampled_from(["go left", "go right", "stop here", "follow the wall"])
commands = st.sampled_from(["turn left", "turn right", "stop", "go forward"])
weights = st.sampled_from([1.0, 0.5, 1 / 3, 2.0])
samples = st.lists(st.builds(Sample, observations, instructions, commands, weights), min_size=1, max_size=40)


@given(samples)
def test_bound_is_nonnegative_and_at_most_the_command_entropy(data: list[Sample]) -> None:
    result = bound(data)
    assert result["lower_bound"] >= 0
    assert result["h_command_given_instruction_observation"] <= result["h_command_given_observation"] + 1e-9
    # The bound reports bits to 6 decimals, and rounding is monotone: the rounded entropy is at most the rounded
    # maximum (log2 3 = 1.5849625007 itself rounds up to 1.584963).
    assert result["h_command_given_observation"] <= round(math.log2(len({s.command for s in data})), 6) + 1e-9


@given(samples)
def test_bound_is_zero_when_the_observation_determines_the_command(data: list[Sample]) -> None:
    by_observation = [Sample(s.observation, s.instruction, f"command of {s.observation}", s.weight) for s in data]
    assert bound(by_observation)["lower_bound"] == 0
    assert bound(by_observation)["h_command_given_observation"] == 0


@given(samples)
def test_bound_is_the_command_entropy_when_the_instruction_determines_the_command(data: list[Sample]) -> None:
    by_instruction = [Sample(s.observation, s.instruction, f"command of {s.instruction}", s.weight) for s in data]
    result = bound(by_instruction)
    assert result["h_command_given_instruction_observation"] == 0
    assert result["lower_bound"] == result["h_command_given_observation"]


@given(samples, st.randoms(use_true_random=False))
def test_bound_is_invariant_to_relabeling_and_order(data: list[Sample], rng: random.Random) -> None:
    rename = {value: f"renamed {i}" for i, value in enumerate(sorted({str(v) for s in data for v in s[:3]}))}
    relabeled = [Sample(rename[str(s.observation)], rename[s.instruction], rename[s.command], s.weight) for s in data]
    rng.shuffle(relabeled)
    assert bound(relabeled) == bound(data)


@settings(max_examples=50)
@given(samples, st.sampled_from([2.0, 3.0, 0.25]))
def test_entropies_do_not_depend_on_the_weights_scale(data: list[Sample], scale: float) -> None:
    scaled = [s._replace(weight=s.weight * scale) for s in data]
    for key in ("h_command_given_observation", "h_command_given_instruction_observation"):
        assert bound(scaled)[key] == pytest.approx(bound(data)[key], abs=2e-6)


def test_conditional_entropy_known_values() -> None:
    assert conditional_entropy([]) == 0.0
    assert conditional_entropy([("o", "a", 1.0), ("o", "b", 1.0)]) == 1.0  # a fair coin at one observation
    assert conditional_entropy([("o", "a", 1.0), ("o", "b", 1.0), ("p", "a", 2.0)]) == 0.5  # half the mass certain
    with pytest.raises(ValueError, match="expected > 0"):
        conditional_entropy([("o", "a", 0.0)])


def test_two_branches_with_their_own_instructions_give_one_bit() -> None:
    """The paper's picture: at one frame, the executed "go right" and a counterfactual "go left"."""
    original = episode_samples([("frame", "turn right")], ["Go right."])
    augmented = original + episode_samples([("frame", "turn left")], ["go left"])
    assert bound(original)["lower_bound"] == 0
    assert bound(augmented) == {
        "h_command_given_observation": 1.0, "h_command_given_instruction_observation": 0.0, "lower_bound": 1.0,
        "samples": 2, "observations": 1, "observations_with_several_commands": 1,
        "mean_commands_per_observation": 2.0}


def test_episode_samples_split_the_weight_over_the_instructions() -> None:
    out = episode_samples([("o1", "stop"), ("o2", "go forward")], ["Move  past the CHAIR!", "stop"])
    assert [s.instruction for s in out] == ["move past the chair", "stop"] * 2
    assert [s.weight for s in out] == [0.5] * 4
    assert instruction_key("Turn-left, then stop.") == "turn left then stop"


# -- the report of a pipeline run ------------------------------------------------------------------


def _args(src: Path, out: Path, policy: str) -> list[str]:
    return ["--config=augment:tiny", f"--config.src={src}", f"--config.out={out}", "--config.vlm.backend=oracle",
            f"--config.atomic_policy={policy}"]


def _report_files(out: Path) -> dict[str, str]:
    files = [out / "report.json", out / "report.md", *sorted((out / "figures").glob("*"))]
    return {str(p.relative_to(out)): hashlib.sha256(p.read_bytes()).hexdigest() for p in files}


@pytest.mark.slow
def test_report_has_the_bound_and_pictures_and_is_rewritten_to_the_same_bytes(
        trajectories: list[Path], atomic_run: str, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    from PIL import Image

    src, out = trajectories[0].parents[1], tmp_path / "out"
    assert cli.run(main, _args(src, out, atomic_run)) == 0, capsys.readouterr().err
    report = json.loads((out / "report.json").read_text())
    assert list(report["information"]) == ["before", "after", "after_branch_frames_only"]
    before, after = report["information"]["before"], report["information"]["after"]
    for result in report["information"].values():
        assert result["lower_bound"] == pytest.approx(
            result["h_command_given_observation"] - result["h_command_given_instruction_observation"], abs=2e-6)
    # Identity observations: the original data executes one command per frame.
    assert before["h_command_given_observation"] == before["lower_bound"] == 0
    assert before["observations"] > 0 and after["observations"] >= before["observations"]
    if report["stages"]["actions"]["kept"]:
        assert after["observations_with_several_commands"] > 0 and after["lower_bound"] > 0
    markdown = (out / "report.md").read_text()
    assert "## Information bound" in markdown and "H(l^a | o) - H(l^a | l, o)" in markdown

    assert all(len(f["branches"]) >= 2 and len({b["command"] for b in f["branches"]}) >= 2
               for f in report["figures"])
    for figure in report["figures"]:
        path = out / figure["file"]
        assert path.read_bytes().startswith(PNG_SIGNATURE) and path.stat().st_size < 300_000
        with Image.open(path) as img:
            img.verify()
        assert f"]({figure['file']})" in markdown
    assert sorted(f["file"] for f in report["figures"]) == [p for p in _report_files(out) if p.startswith("figures/")]

    first = _report_files(out)
    for name in first:
        (out / name).unlink()  # the rerun must write them again, not find them
    assert cli.run(main, _args(src, out, atomic_run)) == 0, capsys.readouterr().err
    assert _report_files(out) == first


def test_figures_pick_the_first_point_with_two_different_commands_per_trajectory() -> None:
    from cast_jax.augment.figures import decision_points

    def row(traj: str, frame: int, index: int, command: str, instruction: str = "") -> dict:
        return {"key": f"{traj}:{frame}:{index}", "trajectory": traj, "frame": frame, "command": command,
                "instruction": instruction or command}

    rows = [row("b/t", 3, 0, "turn left"), row("b/t", 3, 1, "stop"), row("a/t", 9, 0, "stop"),
            row("a/t", 9, 1, "stop"), row("a/t", 12, 0, "stop"), row("a/t", 12, 1, "turn left"),
            row("c/t", 4, 0, "stop"), row("a/t", 5, 1, "go forward"), row("a/t", 5, 0, "turn right")]
    points = decision_points(rows, count=5)
    # a/t 9 and c/t 4 have one command only; a/t 12 is the second point of a trajectory already drawn.
    assert [(t, b) for t, b, _ in points] == [("a/t", 5), ("b/t", 3)]
    assert [r["command"] for r in points[0][2]] == ["turn right", "go forward"]
    assert decision_points(rows, count=1) == points[:1]
    # Overlapping windows propose the same branch at a shared frame: drawn and captioned once.
    again = [row("a/t", 5, 2, "go forward"), row("a/t", 5, 3, "go forward", "move to the chair")]
    assert [(r["command"], r["instruction"]) for r in decision_points(rows + again, count=1)[0][2]] == [
        ("turn right", "turn right"), ("go forward", "go forward"), ("go forward", "move to the chair")]
