"""Manipulation branches in the CAST schema: per-step actions with explicit masks; navigation data unchanged."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import tensorflow_datasets as tfds

from cast_jax.data import schema, testing
from cast_jax.data.config import DataSource, FrameConfig, Normalization, PipelineConfig, TrajectoryConfig
from cast_jax.data.pipeline import DataPipeline

START, BRANCH = 2, 6
CF_ACTION = np.array([0.01, -0.02, 0.0, 0.0, 0.0, 0.1, 0.0], np.float32)


def manip_episode(tag: int, n: int = 10) -> schema.Episode:
    """A hindsight episode with tagged frames, end-effector poses and 7-D actions (gripper 0 or 1)."""
    rng = np.random.default_rng(tag)
    positions, yaws = testing.random_walk(rng, n, 0.02)
    actions = rng.normal(0, 0.02, (n, 7)).astype(np.float32)
    actions[:, 6] = rng.integers(0, 2, n)
    images = [schema.encode_image(testing.frame_image(tag, i, 32, 32)) for i in range(n)]
    return schema.hindsight_episode(f"ep{tag}", "tabletop", images, positions, yaws, ["pick up the red block"],
                                    0.03, actions=actions)


def counterfactual(source: schema.Episode) -> schema.Episode:
    return schema.manipulation_counterfactual(source, start=START, branch_frame=BRANCH, action=CF_ACTION,
                                              instruction="pick up the green cup", atomic_command="move left",
                                              counterfactual_index=0)


@pytest.fixture(scope="module")
def manip_cast(tmp_path_factory) -> tuple[Path, schema.Episode, schema.Episode]:
    root = tmp_path_factory.mktemp("manip_cast")
    source = manip_episode(1)
    cf = counterfactual(source)
    schema.write_episodes(root, "manip_cast", {"train": [source, cf]}, action_dim=7)
    return root, source, cf


def frames(data_dir: Path, name: str, standardize: str, branches: tuple[str, ...], tmp_path, horizon: int,
           **trajectory) -> dict[str, np.ndarray]:
    """Every training frame of one ordered pass, concatenated."""
    src = DataSource(name=name, data_dir=str(data_dir), standardize=standardize, branches=branches)
    config = PipelineConfig(sources=(src,), trajectory=TrajectoryConfig(horizon=horizon, **trajectory),
                            frames=FrameConfig(image_size=(32, 32)), batch_size=4, normalization=Normalization.NONE,
                            num_threads=1, statistics_dir=str(tmp_path / "stats"))
    batches = list(DataPipeline(config, train=False, metadata=True))
    return {k: np.concatenate([b[k] for b in batches]) for k in batches[0]}


def test_the_counterfactual_is_the_prefix_then_the_atomic_action(manip_cast):
    root, source, cf = manip_cast
    builder = tfds.builder_from_directory(str(root / "manip_cast" / "1.0.0"))
    assert builder.info.features["steps"]["action"].shape == (7,)
    episodes = {ep["episode_metadata"]["episode_id"].decode(): ep for ep in tfds.as_numpy(builder.as_dataset("train"))}
    read = episodes[cf.episode_id]
    meta, steps = read["episode_metadata"], list(read["steps"])
    assert (meta["branch"], meta["branch_index"], meta["atomic_command"]) == (b"counterfactual", BRANCH - START,
                                                                              b"move left")
    assert [s["is_observed"] for s in steps] == [True] * (BRANCH - START + 1)  # observed up to b, nothing after
    actions = np.stack([s["action"] for s in steps])
    np.testing.assert_array_equal(actions[:-1], source.actions[START:BRANCH])
    np.testing.assert_array_equal(actions[-1], CF_ACTION)
    assert [s["observation"]["image"] for s in steps] == list(source.images[START : BRANCH + 1])
    np.testing.assert_array_equal(np.stack([s["action"] for s in episodes["ep1"]["steps"]]), source.actions)


def test_counterfactual_frames_train_on_the_new_label_with_their_masks(manip_cast, tmp_path):
    root, source, _ = manip_cast
    only_b = frames(root, "manip_cast", "cast_manip", ("counterfactual",), tmp_path, 1, counterfactual_label_frames=0)
    assert only_b["frame_index"].tolist() == [BRANCH - START]
    np.testing.assert_array_equal(only_b["actions"][0, 0], CF_ACTION)
    assert only_b["instruction"].tolist() == [b"pick up the green cup"] and only_b["action_mask"].all()
    assert testing.decode_frame_tag(only_b["image"][0]) == (1, BRANCH)
    prefix = frames(root, "manip_cast", "cast_manip", ("counterfactual",), tmp_path, 2)
    # Chunks of 2: the frame before b ends in the atomic action; b's second step is past the episode (masked).
    by_frame = {int(t): i for i, t in enumerate(prefix["frame_index"])}
    assert sorted(by_frame) == list(range(BRANCH - START + 1))
    last = by_frame[BRANCH - START]
    np.testing.assert_array_equal(prefix["action_mask"][last], [True, False])
    np.testing.assert_array_equal(prefix["actions"][by_frame[BRANCH - START - 1], 1], CF_ACTION)
    hindsight = frames(root, "manip_cast", "cast_manip", ("hindsight",), tmp_path, 1)
    assert len(hindsight["frame_index"]) == len(source)
    for i, t in enumerate(hindsight["frame_index"]):
        np.testing.assert_array_equal(hindsight["actions"][i, 0], source.actions[t])


def test_actions_must_fit_the_episode_and_the_dataset(tmp_path):
    source = manip_episode(2, n=6)
    with pytest.raises(ValueError, match=r"episode 'ep2', field action: shape \(5, 7\), expected \(6, D\)"):
        schema.hindsight_episode("ep2", "tabletop", source.images, source.positions, source.yaws, [], 0.03,
                                 actions=source.actions[:5])
    with pytest.raises(ValueError, match=r"episode 'ep2', field action: 7-D actions, but the dataset is written with "
                                         r"action_dim=None"):
        schema.write_episodes(tmp_path, "mixed", {"train": [source]})
    navigation = testing.tagged_episode("sim", "nav0", 0, 8)
    with pytest.raises(ValueError, match=r"episode 'nav0', field action: no actions, but the dataset is written "
                                         r"with action_dim=7"):
        schema.write_episodes(tmp_path, "mixed", {"train": [navigation]}, action_dim=7)
    with pytest.raises(ValueError, match=r"field action: the counterfactual action has shape \(6,\), expected \(7,\)"):
        schema.manipulation_counterfactual(source, start=0, branch_frame=3, action=np.zeros(6), instruction="x",
                                           atomic_command="move up", counterfactual_index=0)


def features_1_0_0():
    """The schema's on-disk layout before per-step actions (schema 1.0.0), frozen here as it was written."""
    f = tfds.features
    step = f.FeaturesDict({
        "observation": f.FeaturesDict({"image": f.Tensor(shape=(), dtype=np.object_),
                                       "position": f.Tensor(shape=(2,), dtype=np.float32),
                                       "yaw": f.Tensor(shape=(), dtype=np.float32)}),
        **{k: f.Tensor(shape=(), dtype=np.bool_) for k in ("is_observed", "is_first", "is_last", "is_terminal")},
    })
    metadata = f.FeaturesDict({
        **{k: f.Text() for k in ("episode_id", "dataset_name", "file_path", "branch", "source_episode_id",
                                 "atomic_command")},
        "waypoint_spacing": f.Tensor(shape=(), dtype=np.float32), "instructions": f.Sequence(f.Text()),
        **{k: f.Tensor(shape=(), dtype=np.int32) for k in ("source_start", "branch_index", "counterfactual_index")},
    })
    return f.FeaturesDict({"steps": f.Dataset(step), "episode_metadata": metadata})


def test_navigation_datasets_written_before_read_as_before(tmp_path):
    episodes = [testing.tagged_episode("sim_office", f"ep{k}", k, 12 + k, seed=k, instructions=[f"go to door {k}"])
                for k in range(2)]
    old = tfds.dataset_builders.store_as_tfds_dataset(
        name="old_nav", version="1.0.0", features=features_1_0_0(), data_dir=str(tmp_path / "old"),
        split_datasets={"train": [(ep.episode_id, ep.to_example()) for ep in episodes]})
    schema.canonical_records(Path(old.data_dir))
    new = schema.write_episodes(tmp_path / "new", "old_nav", {"train": episodes})
    assert "action" not in tfds.builder_from_directory(str(new)).info.features["steps"]
    name = "old_nav-train.tfrecord-00000-of-00001"
    assert (Path(old.data_dir) / name).read_bytes() == (new / name).read_bytes()
    read_old = frames(tmp_path / "old", "old_nav", "cast", (), tmp_path / "a", 8)
    read_new = frames(tmp_path / "new", "old_nav", "cast", (), tmp_path / "b", 8)
    assert read_old.keys() == read_new.keys()
    for k in read_old:
        np.testing.assert_array_equal(read_old[k], read_new[k])
