"""The manipulation counterfactual prompt and the tabletop oracle that answers it.

The property tests replay scripted tabletop demonstrations (planner only, no rendering) to every decision
point (the start of a subtask segment) and check each oracle task with the tabletop's own goals, planner,
labels and detectors: it names its goal, its subtask is the label of the planner's first step towards that
goal from the true state there, and the planner, started there, achieves it.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from cast_jax.augment import prompts
from cast_jax.augment.vlm import AnswerError, ValidatingBackend, VLMResponse
from cast_jax.augment.vlm.tabletop_oracle import MissingScenesError, TabletopOracleBackend, counterfactual_tasks
from cast_jax.augment.vlm.wrappers import semantic_problem
from cast_jax.data.schema import encode_image
from cast_jax.tabletop import goals, gripper, labels, planner
from cast_jax.tabletop.demos import MAX_STEPS, demo_setup
from cast_jax.tabletop.scene import Item, Scene, scene_to_dict

JPEG = encode_image(np.zeros((8, 8, 3), np.uint8))


def replay(seed: int):
    """Demonstration `seed` without frames: (scene, goal, [(state before step t, subtask t)], planner config)."""
    scene, goal, start, config = demo_setup(seed)
    state, steps = gripper.initial_state(scene, start), []
    for _ in range(MAX_STEPS):
        action, phase = planner.plan(scene, state, goal, config)
        held = scene.items[state.held].name if state.held != gripper.NOT_HELD else ""
        steps.append((state, labels.subtask(scene, goal, phase, held)))
        if phase == "done":
            break
        state = gripper.step(scene, state, action)
    return scene, goal, steps, config


def decision_points(steps) -> list[int]:
    return [t for t in range(len(steps)) if t == 0 or steps[t][1] != steps[t - 1][1]]


def write_scenes(root: Path, seeds: list[int]) -> dict[int, str]:
    entries, paths = {}, {}
    for seed in seeds:
        scene, goal, _, _ = demo_setup(seed)
        paths[seed] = f"tabletop/train/{seed:05d}"
        entries[paths[seed]] = {"scene": scene_to_dict(scene), "goal": {"object": goal.object, "vessel": goal.vessel},
                                "start": [0.0] * 6}
    (root / "scenes.json").write_text(json.dumps(entries))
    return paths


def request_at(scene, goal, steps, t: int, episode: str):
    executed = steps[t][1]
    done = list(dict.fromkeys(s for _, s in steps[:t]))
    offered = labels.offered_subtasks(scene, labels.held_at(scene, goal, executed),
                                      labels.lowered_at(scene, goal, executed))
    if all(o == executed for o in offered):
        return None
    return prompts.manip_counterfactual_request(JPEG, [goals.describe(scene, goal)], done, executed, offered,
                                                {"episode": episode, "frame": t})


def test_request_fills_the_prompt_and_enums_the_subtasks() -> None:
    request = prompts.manip_counterfactual_request(
        JPEG, ["put the red block in the blue bowl"], ["pick up the red block"], "move the red block to the blue bowl",
        ["move the red block to the blue bowl", "move the red block to the green plate", "release the red block"],
        {"episode": "tabletop/train/00000", "frame": 12})
    assert request.stage == "manip_counterfactual" and request.images == (JPEG,)
    assert "{" not in request.prompt and 'starting the subtask "move the red block to the blue bowl"' in request.prompt
    assert "1. put the red block in the blue bowl" in request.prompt and "- release the red block" in request.prompt
    enum = request.schema["properties"]["counterfactuals"]["items"]["properties"]["subtask"]["enum"]
    assert list(enum) == ["move the red block to the green plate", "release the red block"]
    assert request.ref["executed"] == "move the red block to the blue bowl"
    assert list(request.ref["subtasks"]) == list(enum)
    with pytest.raises(ValueError, match="at least one subtask"):
        prompts.manip_counterfactual_request(JPEG, ["pick up the red block"], [], "stop", ["stop"], {})
    with pytest.raises(ValueError, match="task instructions"):
        prompts.manip_counterfactual_request(JPEG, [], [], "stop", ["pick up the red block"], {})


def test_semantic_check_refuses_the_executed_subtask_and_repeats() -> None:
    request = prompts.manip_counterfactual_request(
        JPEG, ["pick up the red block"], [], "pick up the red block",
        ["pick up the red block", "pick up the green cup"], {"episode": "e", "frame": 0})

    def item(task: str, subtask: str = "pick up the green cup") -> dict:
        return {"task": task, "subtask": subtask, "reasoning": ""}

    assert semantic_problem(request, {"counterfactuals": [item("pick up the green cup")]}) is None
    assert "executed" in semantic_problem(request, {"counterfactuals": [item("x", "pick up the red block")]})
    assert "repeats" in semantic_problem(request, {"counterfactuals": [item("Pick up the red  block")]})
    assert "repeats" in semantic_problem(request, {"counterfactuals": [item("a b"), item("a b")]})


def test_oracle_answers_validate_and_an_answer_outside_the_enum_does_not(tmp_path: Path) -> None:
    paths = write_scenes(tmp_path, [3])
    scene, goal, steps, _ = replay(3)
    request = request_at(scene, goal, steps, 0, paths[3])
    (response,) = ValidatingBackend(TabletopOracleBackend(tmp_path)).answer([request])
    assert response.answer["counterfactuals"] and response.meta["truth"]["counterfactuals"][0]["correct"]

    class Wrong:
        name = "wrong"

        def answer(self, requests):
            bad = {"counterfactuals": [{"task": "pick up the teal can", "subtask": "pick up the teal can",
                                        "reasoning": ""}]}
            return [VLMResponse(r.id, bad, json.dumps(bad), self.name) for r in requests]

    with pytest.raises(AnswerError, match="subtask"):
        ValidatingBackend(Wrong()).answer([request])


def test_oracle_needs_its_scenes(tmp_path: Path) -> None:
    request = prompts.manip_counterfactual_request(JPEG, ["pick up the red block"], [], "pick up the red block",
                                                   ["pick up the green cup"], {"episode": "e", "frame": 0})
    with pytest.raises(MissingScenesError, match=r"scenes\.json"):
        TabletopOracleBackend(tmp_path).answer([request])
    write_scenes(tmp_path, [0])
    with pytest.raises(MissingScenesError, match="no episode 'e'"):
        TabletopOracleBackend(tmp_path).answer([request])


def test_hand_built_scene_tasks() -> None:
    table = Scene((Item("block_red", "block", "red", 0.35, 0.10), Item("cup_green", "cup", "green", 0.45, -0.10),
                   Item("bowl_blue", "bowl", "blue", 0.45, 0.10), Item("plate_yellow", "plate", "yellow", 0.30, -0.10)))
    put = goals.Goal("block_red", "bowl_blue")
    at_start = counterfactual_tasks(table, put, "pick up the red block")
    assert [(text, subtask) for text, subtask, _ in at_start] == [  # the same object elsewhere starts the same way
        ("put the green cup in the blue bowl", "pick up the green cup"),
        ("pick up the green cup", "pick up the green cup")]
    carrying = counterfactual_tasks(table, put, "move the red block to the blue bowl")
    assert [(text, subtask) for text, subtask, _ in carrying] == [
        ("put the red block on the yellow plate", "move the red block to the yellow plate")]
    offered = ["release the red block"]
    assert counterfactual_tasks(table, put, "move the red block to the blue bowl", offered=offered) == []


@pytest.fixture(scope="module")
def scenes_root(tmp_path_factory) -> tuple[Path, dict[int, str]]:
    root = tmp_path_factory.mktemp("tabletop_scenes")
    return root, write_scenes(root, list(range(40)))


@settings(max_examples=20, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(seed=st.integers(0, 39))
def test_every_oracle_task_is_achievable_and_its_subtask_is_the_planners(scenes_root, seed: int) -> None:
    root, paths = scenes_root
    scene, goal, steps, config = replay(seed)
    backend = ValidatingBackend(TabletopOracleBackend(root))
    for t in decision_points(steps):
        request = request_at(scene, goal, steps, t, paths[seed])
        if request is None:
            continue
        (response,) = backend.answer([request])
        assert semantic_problem(request, response.answer) is None
        state = steps[t][0]
        held = scene.items[state.held].id if state.held != gripper.NOT_HELD else ""
        assert labels.held_at(scene, goal, steps[t][1]) == held  # what the oracle assumes is the truth
        expected = [text for text, _, _ in counterfactual_tasks(scene, goal, steps[t][1], request.ref["subtasks"])]
        answered = [item["task"] for item in response.answer["counterfactuals"]]
        assert answered == expected[: prompts.MAX_MANIP_COUNTERFACTUALS]
        for item in response.answer["counterfactuals"]:
            target = goals.parse(scene, item["task"])
            assert goals.describe(scene, target) == item["task"]
            assert not target.achieved(scene, state)
            _, phase = planner.plan(scene, state, target, config)  # the arm's own planner settings
            holding = scene.items[state.held].name if state.held != gripper.NOT_HELD else ""
            assert labels.subtask(scene, target, phase, holding) == item["subtask"]
            run = state
            for _ in range(2 * MAX_STEPS):
                action, phase = planner.plan(scene, run, target, config)
                if phase == "done":
                    break
                run = gripper.step(scene, run, action)
            assert target.achieved(scene, run), (seed, t, item)


def test_oracle_proposes_tasks_at_most_decision_points(scenes_root) -> None:
    """Not vacuous: over 40 demonstrations most decision points with an alternative get tasks."""
    root, paths = scenes_root
    backend = TabletopOracleBackend(root)
    asked = answered = 0
    for seed in range(40):
        scene, goal, steps, _ = replay(seed)
        for t in decision_points(steps):
            request = request_at(scene, goal, steps, t, paths[seed])
            if request is not None:
                asked += 1
                answered += bool(backend.answer([request])[0].answer["counterfactuals"])
    assert asked >= 40 and answered >= 0.8 * asked, (asked, answered)


def test_each_domain_takes_its_own_oracle() -> None:
    from cast_jax.augment import backends
    from cast_jax.errors import ConfigError
    from cast_jax.train.config_loading import config_from_args

    backends.check(config_from_args("augment:manip", []))  # tabletop_oracle by default
    with pytest.raises(ConfigError, match="the oracle of manipulation runs is tabletop_oracle"):
        backends.check(config_from_args("augment:manip", [("vlm.backend", "oracle")]))
    with pytest.raises(ConfigError, match="the oracle of navigation runs"):
        backends.check(config_from_args("augment", [("vlm.backend", "tabletop_oracle")]))


def test_manip_runs_say_what_they_cannot_do(tmp_path: Path, capsys) -> None:
    from cast_jax import cli
    from cast_jax.augment.__main__ import main

    assert cli.run(main, ["--config=augment:manip", "--dry_run"]) == cli.INPUT_ERROR_EXIT
    assert "--dry_run estimates the navigation stages" in capsys.readouterr().err
    args = ["--config=augment:manip", f"--config.src={tmp_path}", f"--config.out={tmp_path / 'out'}",
            "--config.atomic_policy=nowhere"]
    assert cli.run(main, args) == cli.INPUT_ERROR_EXIT
    assert "tfds/tabletop/" in capsys.readouterr().err  # no demonstrations there
    assert cli.run(main, [*args, "--config.counterfactual_actions=planner"]) == cli.INPUT_ERROR_EXIT
    assert "draws its counterfactual actions from the atomic policy" in capsys.readouterr().err
