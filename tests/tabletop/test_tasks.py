import numpy as np
import pytest

from cast_jax.tabletop.goals import Goal, InstructionError, counterfactuals, describe, parse
from cast_jax.tabletop.tasks import TASKS, build_trial, select_tasks


def test_suite_is_six_tasks_twice():
    assert len(TASKS) == 12 and len(select_tasks(["distractors"])) == 6
    assert select_tasks(["simple"]) == [n for n in TASKS if n.startswith("pick/")]
    assert select_tasks(["put/cup_on_plate"]) == ["put/cup_on_plate/clean", "put/cup_on_plate/distractors"]
    with pytest.raises(ValueError, match="unknown task 'fly'"):
        select_tasks(["fly"])


@pytest.mark.parametrize("name", list(TASKS))
def test_trials_are_seeded_and_name_their_target(name):
    trial = build_trial(name, seed=0, index=1)
    again = build_trial(name, seed=0, index=1)
    assert trial.scene == again.scene and trial.instruction == again.instruction
    np.testing.assert_array_equal(trial.start, again.start)
    assert build_trial(name, seed=0, index=2).scene != trial.scene
    assert parse(trial.scene, trial.instruction) == trial.goal
    target = trial.scene.item(trial.goal.object)
    if TASKS[name].distractors:  # the kind alone or the colour alone would not say which
        assert any(o.kind == target.kind for o in trial.scene.objects if o != target)
        assert any(o.colour == target.colour for o in trial.scene.objects if o != target)
    else:
        assert len(trial.scene.objects) == 1


def test_instructions_round_trip_and_counterfactuals_parse(table):
    for goal in (Goal("block_red"), Goal("cup_green", "bowl_blue"), Goal("block_red", "plate_yellow")):
        assert parse(table, describe(table, goal)) == goal
    assert describe(table, Goal("cup_green", "plate_yellow")) == "put the green cup on the yellow plate"
    assert parse(table, "Move the green cup to the blue bowl") == Goal("cup_green", "bowl_blue")
    assert parse(table, "pick up the cup") == Goal("cup_green")  # unique kind: its name alone is enough
    with pytest.raises(InstructionError, match="names none of the scene's objects"):
        parse(table, "pick up the purple frog")


def test_counterfactual_goals(table):
    put = Goal("block_red", "bowl_blue")
    assert counterfactuals(table, put) == [Goal("block_red", "plate_yellow"), Goal("cup_green", "bowl_blue"),
                                           Goal("cup_green")]
    assert counterfactuals(table, Goal("block_red")) == [Goal("block_red", "bowl_blue"),
                                                         Goal("block_red", "plate_yellow"), Goal("cup_green")]
    holding = counterfactuals(table, put, held="block_red")
    assert holding == [Goal("block_red"), Goal("block_red", "plate_yellow")]
    for goal in counterfactuals(table, put):  # each one an instruction the parser reads back
        assert parse(table, describe(table, goal)) == goal
