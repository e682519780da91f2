"""Referring expressions: each phrase names one object, from a landmark or from where the robot stands."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cast_jax.sim import references
from cast_jax.sim.layouts import generate_world
from cast_jax.sim.world import SceneObject, Structure, Wall, World


def _world(objects, structures=(), walls=()) -> World:
    return World("park", 0, tuple(walls), tuple(objects), tuple(structures), (0.0, 0.0, 0.0), (-1, -8, 20, 8), {})


def _tree(i: int, x: float, y: float) -> SceneObject:
    return SceneObject(f"tree_{i}", "tree", "green", x, y, 0.0, "circle", (0.4,), 3.0)


def test_far_and_near_of_two_alike_objects():
    world = _world([_tree(0, 3.5, 4.8), _tree(1, 11.5, 4.8)])
    start = np.zeros(3)
    near, far = world.objects
    assert world.reference(far) is None  # colour and kind tie: the old labeler could not name either tree
    assert references.object_references(world, far, start) == ["the far tree"]
    assert references.object_references(world, near, start) == ["the near tree"]
    # Standing between them, neither is clearly the far one; both are ahead and on the same side.
    assert references.object_references(world, far, np.array([7.5, 0.0, 0.0])) == []


def test_left_and_right_of_two_alike_objects_across_the_heading():
    world = _world([_tree(0, 3.0, 2.0), _tree(1, 3.0, -2.0)])
    left, right = world.objects
    assert references.object_references(world, left, np.zeros(3)) == ["the tree on the left"]
    assert references.object_references(world, right, np.zeros(3)) == ["the tree on the right"]
    # Turned around, left and right swap; facing the pair edge-on, neither side holds.
    assert references.object_references(world, left, np.array([6.0, 0.0, np.pi])) == ["the tree on the right"]
    assert references.object_references(world, left, np.array([3.0, -6.0, np.pi / 2])) == ["the far tree"]


def test_next_to_a_landmark_only_where_it_singles_the_object_out():
    pillar = SceneObject("pillar", "pillar", "grey", 4.5, 0.0, 0.0, "circle", (0.3,), 2.6)
    near = SceneObject("t0", "table", "brown", 4.5, 1.65, 0.0, "box", (0.5, 0.4), 0.8)
    far = SceneObject("t1", "table", "white", 8.0, -1.3, 0.0, "box", (0.5, 0.4), 0.8)
    world = _world([pillar, near, far])
    assert references.landmark_reference(world, near) == "the table next to the pillar"
    assert references.landmark_reference(world, far) is None
    assert references.landmark_reference(world, pillar) is None  # "the pillar" already says it
    crowded = _world([pillar, near, far, SceneObject("t2", "table", "red", 4.5, -1.6, 0.0, "box", (0.5, 0.4), 0.8)])
    assert references.landmark_reference(crowded, near) is None  # two tables beside the pillar


def test_structures_named_with_their_side_and_bare_when_unique():
    walls = [Wall("wall_n", (-1.0, 3.0), (9.0, 3.0), "windows"),
             Wall("wall_s", (-1.0, -3.0), (9.0, -3.0), "white wall"),
             Wall("wall_x", (9.0, -3.0), (9.0, 3.0), "white wall")]
    structures = [Structure("windows", "windows", ("wall_n",), ((0.0, 2.3), (8.0, 2.3))),
                  Structure("white_s", "white wall", ("wall_s",), ((0.0, -2.3), (8.0, -2.3))),
                  Structure("white_x", "white wall", ("wall_x",), ((8.3, -2.0), (8.3, 2.0))),
                  Structure("corridor_left", "corridor on the left", (), ((4.0, 3.3), (4.0, 6.0))),
                  Structure("rows", "rows of chairs", ("c0",), ((5.0, 0.0), (7.0, 0.0)))]
    world = _world([], structures, walls)
    windows, white, _, corridor, rows = world.structures
    assert references.structure_names(world, windows, 1.0) == ["the windows on the left", "the windows"]
    assert references.structure_names(world, white, -1.0) == ["the white wall on the right"]
    assert references.structure_names(world, corridor, 1.0) == ["the corridor on the left", "the corridor"]
    office = generate_world("office", 0)  # two corridors: the side is what tells them apart
    assert references.structure_names(office, office.structure(office.role("corridor_left")), 1.0) == [
        "the corridor on the left"]
    assert references.structure_names(world, rows, 1.0) == ["the rows of chairs"]


@settings(max_examples=30, deadline=None)
@given(kind=st.sampled_from(["office", "kitchen", "park"]), seed=st.integers(0, 10_000),
       x=st.floats(-1.0, 8.0), y=st.floats(-2.0, 2.0), yaw=st.floats(-np.pi, np.pi))
def test_every_phrase_fits_one_object(kind, seed, x, y, yaw):
    """No phrase, from any pose in any generated world, names two objects."""
    world = generate_world(kind, seed)
    pose = np.array([x, y, yaw])
    owners: dict[str, set[str]] = {}
    for obj in world.objects:
        for phrase in references.object_references(world, obj, pose):
            owners.setdefault(phrase, set()).add(obj.id)
    assert all(len(ids) == 1 for ids in owners.values()), owners


@pytest.mark.parametrize("seed", range(5))
def test_benchmark_referents_have_the_benchmark_phrases(seed):
    """The benchmark's relational instructions are phrases the labeler can say, from the start pose."""
    for kind, role, phrase in (("kitchen", "table_near_pillar", "the table next to the pillar"),
                               ("park", "tree_far", "the far tree"), ("office", "door_right", "the door on the right")):
        world = generate_world(kind, seed)
        assert phrase in references.object_references(world, world.object(world.role(role)), np.array(world.start))
