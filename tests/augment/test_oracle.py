"""Oracle backends on generated trajectories: exact answers, and the noisy oracle's accuracy and mistakes."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import pytest

from cast_jax.atomic_commands import ATOMIC_COMMANDS, AtomicCommand
from cast_jax.augment import prompts
from cast_jax.augment.vlm import (
    NoisyOracleBackend,
    OracleBackend,
    ValidatingBackend,
    VLMRequest,
    VLMResponse,
    label_correctness,
)
from cast_jax.augment.vlm.mistakes import COUNTERFACTUAL_MISTAKES, HINDSIGHT_MISTAKES, MOTIONS, mentions, swap_sides
from cast_jax.sim.labeler import OracleLabeler
from cast_jax.sim.world import COLOURS, World

K = 3  # describe's frame subsampling


class AllFeasible(OracleLabeler):
    """Every collision-free command's counterfactual, the executed one included (what the oracle starts from)."""

    def executed_command(self, frame: int) -> None:
        return None


def windows(labeler: OracleLabeler) -> list[tuple[int, int]]:
    """Windows of 10 subsampled frames (inclusive pose ranges), every 5 frames, with a hindsight label."""
    n = len(labeler.yaws)
    spans = [(s, min(s + 10 * K - 1, n - 1)) for s in range(0, n - 10, 5)]
    return [(s, e) for s, e in spans if labeler.hindsight(s, e)]


def ask(backend: Any, requests: list[VLMRequest]) -> list[VLMResponse]:
    return ValidatingBackend(backend).answer(requests)


def strip_colours(text: str) -> str:
    return " ".join(w for w in text.split() if w not in COLOURS)


def check_mistake(kind: str, text: str, source: str, world: World, other_phrases: set[str]) -> None:
    """`text` is a `kind` mistake made from the true `source` (see cast_jax.augment.vlm.mistakes)."""
    assert text != source
    if kind == "side":
        assert text == swap_sides(source)
    elif kind == "colour":
        assert strip_colours(text) == strip_colours(source)
    elif kind == "object":
        named = [m.element.id for m in mentions(text, world)]
        assert named and named != [m.element.id for m in mentions(source, world)]
    elif kind == "motion":
        assert text in MOTIONS
    else:
        assert kind == "command" and text in other_phrases


def test_describe_names_what_the_frame_shows(trajectories: list[Path]) -> None:
    for traj in trajectories:
        labeler = OracleLabeler.from_dir(traj)
        frames = [(i - K, i) for i in range(K, len(labeler.yaws), K)]
        requests = [prompts.describe_request((traj / f"{a}.jpg").read_bytes(), (traj / f"{b}.jpg").read_bytes(),
                                             {"trajectory": str(traj), "frames": [a, b]}) for a, b in frames]
        for (_, cur), response in zip(frames, ask(OracleBackend(), requests), strict=True):
            text = prompts.parse_describe(response.answer)
            assert text.startswith("The robot ")
            for sighting in labeler.scene.frames[cur][:5]:
                assert labeler.world.object(sighting.id).name in text
            assert ("No objects are in view" in text) == (not labeler.scene.frames[cur])


def test_summarize_and_filter_answer_from_the_labeler(trajectories: list[Path]) -> None:
    oracle = OracleBackend()
    checked = 0
    for traj in trajectories:
        labeler = OracleLabeler.from_dir(traj)
        for start, end in windows(labeler):
            truth = labeler.hindsight(start, end)
            ref = {"trajectory": str(traj), "start": start, "end": end}
            summarize = ask(oracle, [prompts.summarize_request(["a description"], ref)])[0]
            assert prompts.parse_summarize(summarize.answer) == truth
            assert label_correctness(summarize, "instructions") == [True] * len(truth)
            wrong = ["move to the moon", "turn around twice"]
            kept, corrected = ask(oracle, [
                prompts.filter_request([wrong[0], truth[-1], wrong[1]], ["go forward"], ref),
                prompts.filter_request(wrong, ["go forward"], ref),
            ])
            assert prompts.parse_filter(kept.answer) == prompts.FilterResult((truth[-1],), ())
            assert prompts.parse_filter(corrected.answer) == prompts.FilterResult((), tuple(truth))
            checked += 1
    assert checked >= 3


def test_counterfactuals_exclude_the_given_executed_command(trajectories: list[Path]) -> None:
    oracle = OracleBackend()
    for traj in trajectories:
        labeler, everything = OracleLabeler.from_dir(traj), AllFeasible.from_dir(traj)
        for frame in range(0, len(labeler.yaws), 4):
            feasible = {cf.command: cf.instruction for cf in everything.counterfactuals(frame)}
            requests = [prompts.counterfactual_request((traj / f"{frame}.jpg").read_bytes(), [], [], executed,
                                                       {"trajectory": str(traj), "frame": frame})
                        for executed in ATOMIC_COMMANDS]
            for executed, response in zip(ATOMIC_COMMANDS, ask(oracle, requests), strict=True):
                proposals = prompts.parse_counterfactual(response.answer)
                commands = [p.command for p in proposals]
                assert len(proposals) == len(response.answer["counterfactuals"])  # nothing repeated
                assert executed not in commands and len(set(commands)) == len(commands)
                assert {p.command: p.instruction for p in proposals} == {
                    c: i for c, i in feasible.items() if c != executed}
                if executed == labeler.executed_command(frame):
                    assert [(p.command, p.instruction) for p in proposals] == [
                        (cf.command, cf.instruction) for cf in labeler.counterfactuals(frame)]


def test_oracle_reads_refs_relative_to_root_and_names_missing_keys(trajectories: list[Path]) -> None:
    traj = trajectories[0]
    absolute = prompts.summarize_request(["d"], {"trajectory": str(traj), "start": 0, "end": 20})
    relative = prompts.summarize_request(["d"], {"trajectory": f"{traj.parent.name}/{traj.name}", "start": 0,
                                                 "end": 20})
    assert relative.id != absolute.id
    assert (OracleBackend(root=traj.parent.parent).answer([relative])[0].answer
            == OracleBackend().answer([absolute])[0].answer)
    with pytest.raises(ValueError, match=r"has no ref\['end'\]"):
        OracleBackend().answer([prompts.summarize_request(["d"], {"trajectory": str(traj), "start": 0})])
    with pytest.raises(ValueError, match="cannot answer stage 'other'"):
        OracleBackend().answer([VLMRequest("other", "1", "", (), {}, {})])
    with pytest.raises(ValueError, match=r"accuracy_hindsight must be in \[0, 1\]"):
        NoisyOracleBackend(accuracy_hindsight=1.5)


# -- the noisy oracle ----------------------------------------------------------------------------

MIN_DRAWS = 2000


def tolerance(p: float, n: int) -> float:
    """Four binomial standard deviations of an observed fraction: a correct knob fails once in ~16,000 seeds."""
    return 4 * math.sqrt(p * (1 - p) / n)


def test_noisy_hindsight_accuracy_of_what_filter_keeps(trajectories: list[Path]) -> None:
    noisy = NoisyOracleBackend(accuracy_hindsight=0.6, seed=3)
    labelers = {traj: OracleLabeler.from_dir(traj) for traj in trajectories}
    spans = [(traj, w) for traj, lab in labelers.items() for w in windows(lab)]
    correct, kinds, variant = [], set(), 0
    while len(correct) < MIN_DRAWS:
        for traj, (start, end) in spans:
            ref = {"trajectory": str(traj), "start": start, "end": end, "variant": variant}  # a new request
            summary = ask(noisy, [prompts.summarize_request(["a description"], ref)])[0]
            given = prompts.parse_summarize(summary.answer)
            if not given:
                continue
            response = ask(noisy, [prompts.filter_request(given, ["go forward"], ref)])[0]
            result = prompts.parse_filter(response.answer)
            assert set(result.best) <= set(given) and not set(result.new) & set(given)
            assert len(result.kept) == len(result.best) + len(result.new)
            truth, world = labelers[traj].hindsight(start, end), labelers[traj].world
            for field in ("best", "new"):
                for text, record in zip(response.answer[field], response.meta["truth"][field], strict=True):
                    assert record["correct"] == (text in truth)  # the recorded truth is the labeler's
                    if not record["correct"]:
                        assert record["mistake"] in HINDSIGHT_MISTAKES
                        check_mistake(record["mistake"], text, record["source"], world, set())
                        kinds.add(record["mistake"])
                    correct.append(record["correct"])
        variant += 1
    accuracy = sum(correct) / len(correct)
    assert abs(accuracy - 0.6) < tolerance(0.6, len(correct)), (accuracy, len(correct))
    assert {"colour", "object", "side"} <= kinds


def test_noisy_counterfactual_accuracy_and_mistakes(trajectories: list[Path]) -> None:
    noisy = NoisyOracleBackend(accuracy_counterfactual=0.7, seed=3)
    correct, kinds, variant = [], set(), 0
    while len(correct) < MIN_DRAWS:
        for traj in trajectories:
            labeler, everything = OracleLabeler.from_dir(traj), AllFeasible.from_dir(traj)
            for frame in range(0, len(labeler.yaws), 3):
                executed = labeler.executed_command(frame) or AtomicCommand.STOP
                feasible = {cf.command: cf.instruction for cf in everything.counterfactuals(frame)}
                pairs = {(c, i) for c, i in feasible.items() if c != executed}
                ref = {"trajectory": str(traj), "frame": frame, "variant": variant}
                response = ask(noisy, [prompts.counterfactual_request(b"\xff\xd8\xff", [], [], executed, ref)])[0]
                proposals = prompts.parse_counterfactual(response.answer)
                assert {p.command for p in proposals} == {c for c, _ in pairs}  # commands untouched
                for p, record in zip(proposals, response.meta["truth"]["counterfactuals"], strict=True):
                    assert record["correct"] == ((p.command, p.instruction) in pairs)
                    if not record["correct"]:
                        assert record["mistake"] in COUNTERFACTUAL_MISTAKES
                        others = {i for c, i in feasible.items() if c != p.command} | set(ATOMIC_COMMANDS)
                        check_mistake(record["mistake"], p.instruction, record["source"], labeler.world, others)
                        kinds.add(record["mistake"])
                    correct.append(record["correct"])
        variant += 1
    accuracy = sum(correct) / len(correct)
    assert abs(accuracy - 0.7) < tolerance(0.7, len(correct)), (accuracy, len(correct))
    assert {"command", "side"} <= kinds


def test_noisy_answers_depend_on_the_request_only(trajectories: list[Path]) -> None:
    traj = trajectories[1]
    requests = [prompts.counterfactual_request(b"\xff\xd8\xff", [], [], "stop", {"trajectory": str(traj), "frame": f})
                for f in range(0, 30, 3)]
    requests += [prompts.summarize_request(["d"], {"trajectory": str(traj), "start": s, "end": s + 20})
                 for s in range(0, 10, 2)]
    one_by_one = [NoisyOracleBackend(0.5, 0.5).answer([r])[0] for r in requests]
    batched = NoisyOracleBackend(0.5, 0.5).answer(requests[::-1])[::-1]
    assert batched == one_by_one
    assert NoisyOracleBackend(0.5, 0.5, seed=1).answer(requests) != one_by_one
    labels = [c for r in one_by_one for f in ("counterfactuals", "instructions") for c in label_correctness(r, f) or []]
    assert 0 < sum(labels) < len(labels)
