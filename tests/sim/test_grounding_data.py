"""cast_jax.sim.grounding_data: every frame faces a coloured pair with both in view and seen (not behind a wall) and
is labelled once per name,
each label heading for the object it names; the command line writes a dataset the input pipeline reads."""

from __future__ import annotations

import io

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from PIL import Image

from cast_jax.atomic_commands import AtomicCommand
from cast_jax.data import schema
from cast_jax.sim import geometry, grounding, grounding_data
from cast_jax.sim.constants import CAMERA_FOV, WAYPOINT_SPACING
from cast_jax.sim.labeler import TURN_BEARING, VEER_BEARING, command_toward, primitive_chunk
from cast_jax.sim.layouts import generate_world
from cast_jax.sim.scene import sightings


@given(st.floats(-np.pi, np.pi))
def test_command_toward_turns_to_the_bearings_side_by_its_size(angle: float):
    command = command_toward(angle)
    if abs(angle) <= VEER_BEARING:
        assert command == AtomicCommand.GO_FORWARD
        return
    assert command.value.endswith("left" if angle > 0 else "right")
    assert command.value.startswith("turn" if abs(angle) > TURN_BEARING else "adjust")
    # the command's own motion turns the same way
    assert np.sign(grounding.chunk_bearing(primitive_chunk(command))) == np.sign(angle)


def test_coloured_pairs_are_two_same_kind_objects_of_two_colours():
    world = generate_world("kitchen", 3)
    pairs = grounding_data.coloured_pairs(world)
    assert {a.kind for a, _ in pairs} == {"garbage bin", "couch"}  # the tables are named by place, not colour
    for a, b in pairs:
        assert a.kind == b.kind and a.colour != b.colour and a.id != b.id


def _decode(episode: schema.Episode) -> np.ndarray:
    """[8, 2] the episode's chunk in the robot frame, per-step deltas in waypoint-spacing units."""
    pose = np.array([*episode.positions[0], episode.yaws[0]])
    return np.diff(geometry.to_robot_frame(episode.positions, pose), axis=0) / WAYPOINT_SPACING


def test_each_frame_is_labelled_once_per_name_and_heads_for_the_named_object():
    episodes = [e for i in range(6) for e in grounding_data.world_episodes(i, seed=0, image_size=32)]
    assert len(episodes) >= 12 and len(episodes) % 2 == 0
    worlds = {}
    for first, second in zip(episodes[::2], episodes[1::2], strict=True):
        assert first.images[0] == second.images[0] and first.instructions != second.instructions
        for episode in (first, second):
            assert episode.observed.tolist() == [True] + [False] * 8 and episode.branch == schema.Branch.HINDSIGHT
            kind, index, _ = episode.episode_id.split("/")
            if index not in worlds:
                world_seed = int(np.random.SeedSequence([0, int(index), grounding_data.STREAM]).generate_state(1)[0])
                worlds[index] = generate_world(kind, world_seed)
            (named,) = [o for o in worlds[index].objects
                        if episode.instructions == (f"move to the {o.colour} {o.kind}",)]
            (other,) = [o for o in worlds[index].objects if o.kind == named.kind and o.id != named.id]
            pose = np.array([*episode.positions[0], episode.yaws[0]])
            mine, theirs = grounding.bearing(pose, named.position), grounding.bearing(pose, other.position)
            assert max(abs(mine), abs(theirs)) < CAMERA_FOV / 2 and abs(mine - theirs) >= grounding.MIN_SEPARATION
            assert {named.id, other.id} <= {s.id for s in sightings(worlds[index], pose)}
            np.testing.assert_allclose(_decode(episode), primitive_chunk(command_toward(mine)), atol=1e-9)
            heading = grounding.chunk_bearing(_decode(episode))
            assert abs(heading - mine) < abs(heading - theirs) or command_toward(mine) == command_toward(theirs)


def test_the_command_line_writes_a_dataset_the_pipeline_reads(tmp_path, capsys):
    import tensorflow_datasets as tfds

    counts = grounding_data.main([f"--out={tmp_path / 'g'}", "--worlds=12", "--image_size=32"])
    assert counts["train"] > 0 and counts["val"] > 0
    builder = tfds.builder_from_directory(str(tmp_path / "g" / "tfds" / grounding_data.DATASET / "1.0.0"))
    assert {s: builder.info.splits[s].num_examples for s in ("train", "val")} == counts
    assert "sim_grounding:" in capsys.readouterr().out


def test_bad_arguments_and_a_used_folder_are_refused_before_writing(tmp_path):
    with pytest.raises(grounding_data.GroundingDataError, match="worlds must be >= 11, got 3; image_size"):
        grounding_data.write(tmp_path / "a", worlds=3, image_size=4)
    assert not (tmp_path / "a").exists()
    (tmp_path / "b").mkdir()
    (tmp_path / "b" / "keep.txt").write_text("mine")
    with pytest.raises(FileExistsError, match="--out="):
        grounding_data.write(tmp_path / "b", worlds=11, image_size=16)
    assert (tmp_path / "b" / "keep.txt").read_text() == "mine"


@pytest.mark.parametrize("image_size", [64, 128])  # squares of 8 px or more: JPEG keeps their colour
def test_each_square_is_named_once_and_its_label_heads_for_it(image_size: int):
    from cast_jax.sim.world import COLOURS

    for index in range(20):
        first, second = grounding_data.squares_episodes(index, seed=0, image_size=image_size)
        assert first.images[0] == second.images[0] and first.instructions != second.instructions
        image = np.asarray(Image.open(io.BytesIO(first.images[0])).convert("RGB"))
        centres = {}
        for episode in (first, second):
            colour = episode.instructions[0].split()[3]
            near = np.abs(image.astype(int) - COLOURS[colour]).sum(-1) < 60  # the frames are JPEG
            columns = np.nonzero(near.sum(axis=0) >= image_size // 16)[0]
            assert abs(len(columns) - image_size // 8) <= 2  # one square of that colour (its JPEG edges blur)
            centres[colour] = columns.mean() + 0.5
        for episode in (first, second):
            colour = episode.instructions[0].split()[3]
            (other,) = set(centres) - {colour}
            heading = grounding.chunk_bearing(_decode(episode))
            # left of the image centre is a left turn; the chunk heads nearer its square's side than the other's
            mine, theirs = (np.arctan((image_size / 2 - centres[c]) / (image_size / 2)) for c in (colour, other))
            np.testing.assert_allclose(_decode(episode), primitive_chunk(command_toward(mine)), atol=1e-9)
            assert abs(heading - mine) < abs(heading - theirs) or command_toward(mine) == command_toward(theirs)


def test_the_squares_scene_from_the_command_line_and_an_unknown_scene_refused(tmp_path):
    counts = grounding_data.main([f"--out={tmp_path / 'sq'}", "--worlds=11", "--image_size=16", "--scene=squares"])
    assert counts == {"train": 18, "val": 4}  # images 0 and 10 are validation images, two names each
    with pytest.raises(grounding_data.GroundingDataError, match="scene must be one of worlds, squares, got 'dots'"):
        grounding_data.write(tmp_path / "x", worlds=11, scene="dots")
    assert not (tmp_path / "x").exists()


def test_the_squares_palette_is_chosen_and_a_bad_one_refused(tmp_path):
    palette = ("red", "blue")
    for index in range(10):
        names = {e.instructions[0].split()[3] for e in grounding_data.squares_episodes(index, 0, 16, palette)}
        assert names == set(palette)  # both squares, each of its own palette colour
    counts = grounding_data.main([f"--out={tmp_path / 'two'}", "--worlds=11", "--image_size=16", "--scene=squares",
                                  "--colours=red, blue"])
    assert counts == {"train": 18, "val": 4}
    for colours, message in ((("red",), "two or more distinct names"), (("red", "pink"), "got red, pink"),
                             (("red", "red"), "two or more distinct")):
        with pytest.raises(grounding_data.GroundingDataError, match=message):
            grounding_data.write(tmp_path / "bad", worlds=11, scene="squares", colours=colours)
    with pytest.raises(grounding_data.GroundingDataError, match="colours applies to scene 'squares' only"):
        grounding_data.write(tmp_path / "bad", worlds=11, colours=palette)
    assert not (tmp_path / "bad").exists()


def test_bearing_labels_head_for_the_named_square_exactly():
    from cast_jax.sim.world import COLOURS

    for index in range(10):
        command = grounding_data.squares_episodes(index, 0, 64)
        bearing = grounding_data.squares_episodes(index, 0, 64, labels="bearing")
        for c, b in zip(command, bearing, strict=True):
            assert c.images == b.images and c.instructions == b.instructions  # the same frames, other futures
            image = np.asarray(Image.open(io.BytesIO(b.images[0])).convert("RGB")).astype(int)
            near = np.abs(image - COLOURS[b.instructions[0].split()[3]]).sum(-1) < 60
            centre = np.nonzero(near.sum(axis=0) >= 4)[0].mean() + 0.5
            angle = np.arctan((32 - centre) / 32)  # 90 degree field of view: the focal length is half the width
            assert abs(grounding.chunk_bearing(_decode(b)) - angle) < 0.05  # JPEG blurs the square's edges
        assert grounding.chunk_bearing(_decode(bearing[0])) != grounding.chunk_bearing(_decode(bearing[1]))
    with pytest.raises(grounding_data.GroundingDataError, match="labels must be one of command, bearing, got 'x'"):
        grounding_data.label_chunk(0.1, "x")
    with pytest.raises(grounding_data.GroundingDataError, match="labels must be one of"):
        grounding_data.write("/nonexistent/never", worlds=11, labels="x")
