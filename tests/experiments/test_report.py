"""The experiment's report: pooling over seeds, the CAST - Standard difference, and the files it writes."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from PIL import Image

from cast_jax.experiments import report
from cast_jax.experiments.statistics import newcombe, wilson

TASKS = {"office/chair": "object", "office/door_on_right": "referential", "kitchen/windows": "continuous"}


def evaluation(successes: dict[str, int], trials: int = 4) -> dict:
    """A run_evaluation result with `trials` trials per task and the given successes per task."""
    tasks = {name: {"category": TASKS[name], "instruction": f"go to {name}", "successes": k, "trials": trials}
             for name, k in successes.items()}
    categories = {}
    for t in tasks.values():
        c = categories.setdefault(t["category"], {"successes": 0, "trials": 0})
        c["successes"] += t["successes"]
        c["trials"] += t["trials"]
    overall = {"successes": sum(t["successes"] for t in tasks.values()),
               "trials": sum(t["trials"] for t in tasks.values())}
    return {"overall": overall, "categories": categories, "tasks": tasks}


@pytest.fixture()
def results() -> dict:
    evaluations = {
        "standard": {0: evaluation({"office/chair": 1, "office/door_on_right": 0, "kitchen/windows": 1}),
                     1: evaluation({"office/chair": 2, "office/door_on_right": 1, "kitchen/windows": 0})},
        "cast": {0: evaluation({"office/chair": 4, "office/door_on_right": 2, "kitchen/windows": 3}),
                 1: evaluation({"office/chair": 3, "office/door_on_right": 3, "kitchen/windows": 2})},
        "forward": {0: evaluation({"office/chair": 0, "office/door_on_right": 0, "kitchen/windows": 0})},
    }
    return report.summarize(
        {"scale": "tiny", "seeds": 2, "trials": 4}, evaluations,
        descriptions={"standard": "hindsight only", "cast": "CAST", "forward": "straight"},
        information={"standard": {0: 0.1, 1: 0.2}, "cast": {0: 0.9, 1: 1.1}},
        information_source={"standard": "before", "cast": "after"},
        diagnostics={"cast": {0: {"val/loss": 1.0, "val/steer/all": 0.2}, 1: {"val/loss": 2.0, "val/steer/all": 0.4}}},
        stages={0: {"explore": 3.0, "train_cast": 50.0}}, wall_seconds=12.5)


def test_seeds_and_trials_are_pooled_with_wilson_intervals(results):
    cast = results["arms"]["cast"]
    assert cast["overall"]["successes"] == 17 and cast["overall"]["trials"] == 24
    interval = wilson(17, 24)
    assert cast["overall"]["ci95"] == [round(interval.low, 4), round(interval.high, 4)]
    assert cast["object"] == {"successes": 7, "trials": 8, "rate": 0.875,
                              "ci95": [round(wilson(7, 8).low, 4), round(wilson(7, 8).high, 4)]}
    assert cast["per_seed"]["1"]["referential"]["successes"] == 3
    assert cast["tasks"]["office/chair"] == {"category": "object", "instruction": "go to office/chair",
                                             "successes": 7, "trials": 8, "rate": 0.875}
    assert results["arms"]["forward"]["seeds"] == [0]


def test_the_difference_is_cast_minus_standard_with_newcombes_interval(results):
    d = results["difference"]
    assert d["arms"] == ["cast", "standard"]
    expected = newcombe(17, 24, 5, 24)
    assert d["overall"]["difference"] == round(expected.estimate, 4)
    assert d["overall"]["ci95"] == [round(expected.low, 4), round(expected.high, 4)]
    assert set(d) == {"arms", "object", "referential", "continuous", "overall"}


def test_without_both_arms_there_is_no_difference(results):
    only = report.summarize({"scale": "tiny"}, {"cast": {0: evaluation({"office/chair": 1})}})
    assert only["difference"] is None
    assert "cast - standard" not in report.markdown(only)


def test_markdown_has_every_table(results):
    text = report.markdown(results)
    assert text.startswith("# Steerability experiment")
    assert "| cast | 7/8 = 88% [" in text  # object column of the cast row
    assert "| **cast - standard** | " in text and "+50 pts" in text  # 17/24 - 5/24 overall
    assert '| office/door_on_right | referential | "go to office/door_on_right" | 1/8 | 5/8 | 0/4 |' in text
    assert "| cast | after | 0.900 | 1.100 |" in text  # the information bound per seed
    assert "| cast | 1.500 | 0.300 |" in text  # diagnostics: mean over seeds of val/loss and val/steer/all
    assert "- seed 0: explore 3 s, train_cast 50 s" in text and "this invocation: 12 s" in text
    assert "What the numbers mean" in text


def test_write_puts_json_markdown_and_a_small_chart(results, tmp_path: Path):
    report.write(results, tmp_path)
    assert json.loads((tmp_path / "results.json").read_text()) == json.loads(json.dumps(results))
    assert (tmp_path / "results.md").read_text() == report.markdown(results)
    with Image.open(tmp_path / "results.png") as img:
        assert img.format == "PNG" and img.size[0] > 300
    assert (tmp_path / "results.png").stat().st_size < 300_000
    assert not list(tmp_path.glob("*.tmp"))
