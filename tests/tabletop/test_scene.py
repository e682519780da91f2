import numpy as np
import pytest

from cast_jax.sim.world import COLOURS
from cast_jax.tabletop.constants import PLACEMENT_HIGH, PLACEMENT_LOW
from cast_jax.tabletop.scene import (
    ITEM_COLOURS,
    PLACEMENT_GAP,
    Item,
    Scene,
    generate_scene,
    scene_from_dict,
    scene_to_dict,
)


def test_scene_generation_is_seeded_valid_and_confusable():
    for seed in range(40):
        scene = generate_scene(seed, objects=4, vessels=3)
        assert scene == generate_scene(seed, objects=4, vessels=3)
        assert len(scene.objects) == 4 and len(scene.vessels) == 3
        target, vessel = scene.objects[0], scene.vessels[0]
        # Another object shares the target's kind, another its colour; the same for the vessel.
        assert any(o.kind == target.kind for o in scene.objects[1:])
        assert any(o.colour == target.colour for o in scene.objects[1:])
        assert any(v.kind == vessel.kind for v in scene.vessels[1:])
        xy = np.array([[i.x, i.y] for i in scene.items])
        extents = np.array([i.extent for i in scene.items])
        gaps = np.linalg.norm(xy[:, None] - xy[None], axis=-1) - extents[:, None] - extents[None]
        assert (gaps[~np.eye(len(xy), dtype=bool)] >= PLACEMENT_GAP - 1e-9).all()
        assert (xy - extents[:, None] >= np.array(PLACEMENT_LOW) - 1e-9).all()
        assert (xy + extents[:, None] <= np.array(PLACEMENT_HIGH) + 1e-9).all()
    assert generate_scene(1) != generate_scene(2)


def test_clean_scene_has_no_other_item_of_the_target_kind():
    for seed in range(20):
        scene = generate_scene(seed, objects=3, vessels=2, distractors=False, target_object=("cup", "red"))
        assert scene.objects[0].name == "red cup"
        assert not any(o.kind == "cup" for o in scene.objects[1:])


def test_colours_are_renderable_and_scene_round_trips():
    assert set(ITEM_COLOURS) <= set(COLOURS)
    scene = generate_scene(3)
    assert scene_from_dict(scene_to_dict(scene)) == scene


def test_scene_rejects_duplicate_names_and_unknown_ids(table):
    with pytest.raises(ValueError, match="unique"):
        Scene((Item("a", "block", "red", 0.3, 0.0), Item("b", "block", "red", 0.4, 0.0)))
    with pytest.raises(KeyError, match="no item 'mug'"):
        table.item("mug")
    with pytest.raises(ValueError, match=r"1\.\.6 objects"):
        generate_scene(0, objects=0)
