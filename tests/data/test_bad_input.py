"""Bad input fails with an error naming the dataset, episode and field, or is skipped and counted."""

from __future__ import annotations

import pickle
import shutil

import numpy as np
import pytest
from data_helpers import IMAGE, build_gnm, pipeline_config

from cast_jax.data import rlds, schema, testing
from cast_jax.data.config import DataSource, TrajectoryConfig
from cast_jax.data.pipeline import DataPipeline
from cast_jax.data.spacing import UnknownDatasetError
from data_pipelines.gnm.gnm_dataset_builder import BadTrajectoryError


@pytest.fixture
def raw_gnm(tmp_path):
    testing.write_gnm_folders(tmp_path / "raw", {"sim_park": [10, 12, 9]}, image_size=IMAGE)
    return tmp_path / "raw"


def test_missing_image_is_named(raw_gnm, tmp_path):
    (raw_gnm / "sim_park" / "traj_001" / "4.jpg").unlink()
    shutil.copy(raw_gnm / "sim_park" / "traj_001" / "0.jpg", raw_gnm / "sim_park" / "traj_001" / "12.jpg")
    expected = r"dataset 'sim_park', episode 'traj_001'.*field image: missing image 4"
    with pytest.raises(BadTrajectoryError, match=expected):
        build_gnm(raw_gnm, tmp_path / "out")


def test_pose_image_count_mismatch_is_reported_not_guessed(raw_gnm, tmp_path):
    (raw_gnm / "sim_park" / "traj_002" / "8.jpg").unlink()
    with pytest.raises(BadTrajectoryError, match=r"episode 'traj_002'.*field image: 8 images but 9 poses"):
        build_gnm(raw_gnm, tmp_path / "out")


def test_skip_mode_counts_and_drops_bad_trajectories(raw_gnm, tmp_path, caplog):
    (raw_gnm / "sim_park" / "traj_002" / "8.jpg").unlink()
    builder = build_gnm(raw_gnm, tmp_path / "out", on_bad_trajectory="skip", val_fraction=0.0)
    assert builder.info.splits["train"].num_examples == 2
    assert "skipped 1 of 3 trajectories" in caplog.text


@pytest.mark.parametrize("field", ["position", "yaw"])
def test_nan_pose_is_named(raw_gnm, tmp_path, field):
    path = raw_gnm / "sim_park" / "traj_000" / "traj_data.pkl"
    data = pickle.loads(path.read_bytes())
    data[field] = np.array(data[field], copy=True)
    data[field][3] = np.inf if field == "yaw" else np.nan
    path.write_bytes(pickle.dumps(data))
    with pytest.raises(BadTrajectoryError, match=rf"episode 'traj_000'.*field {field}: NaN or inf at steps \[3\]"):
        build_gnm(raw_gnm, tmp_path / "out")


def test_unknown_gnm_dataset_needs_a_spacing(tmp_path):
    testing.write_gnm_folders(tmp_path / "raw", {"my_robot": [10]}, image_size=IMAGE)
    with pytest.raises(UnknownDatasetError, match="unknown dataset 'my_robot'"):
        build_gnm(tmp_path / "raw", tmp_path / "out")
    (tmp_path / "raw" / "waypoint_spacing.json").write_text('{"my_robot": 0.3}')
    builder = build_gnm(tmp_path / "raw", tmp_path / "out2", val_fraction=0.0)
    assert builder.info.splits["train"].num_examples == 1


def test_unknown_rlds_dataset_name_lists_what_exists(branch_data, tmp_path):
    src = DataSource(name="cast_smi", data_dir=str(branch_data.data_dir))
    with pytest.raises(rlds.DatasetNotFoundError, match=r"unknown dataset 'cast_smi'.*cast_sim"):
        DataPipeline(pipeline_config([src], tmp_path))


def _bridge(tmp_path, bad_episode: int | None):
    rng = np.random.default_rng(0)
    eps = []
    for k in range(3):
        actions = rng.normal(0, 0.02, (12, 7)).astype(np.float32)
        if k == bad_episode:
            actions[5, 2] = np.nan
        eps.append(testing.bridge_episode(k, actions, "wipe the table"))
    return testing.write_bridge_dataset(tmp_path / "rlds", eps)


def test_nan_action_names_dataset_episode_field(tmp_path):
    _bridge(tmp_path, bad_episode=1)
    src = DataSource(name="bridge_dataset", data_dir=str(tmp_path / "rlds"), standardize="bridge")
    expected = r"dataset 'bridge_dataset', episode 'raw/traj1 @ .*field action: NaN"
    with pytest.raises(rlds.BadEpisodeError, match=expected):
        DataPipeline(pipeline_config([src], tmp_path, trajectory=TrajectoryConfig(horizon=4)))


def test_nan_action_skipped_and_counted(tmp_path):
    _bridge(tmp_path, bad_episode=1)
    src = DataSource(name="bridge_dataset", data_dir=str(tmp_path / "rlds"), standardize="bridge")
    cfg = pipeline_config([src], tmp_path, trajectory=TrajectoryConfig(horizon=4), on_bad_episode="skip")
    p = DataPipeline(cfg, train=False)
    frames = sum(len(b["actions"]) for b in p)
    assert frames == 2 * 12
    assert p.skip_counts() == {"bridge_dataset": {"action": 1}}
    assert np.isfinite(p.statistics["bridge_dataset"].mean).all()


def _short_dataset(tmp_path):
    eps = [testing.tagged_episode("sim_office", f"ep{k}", k, n, instructions=["go"]) for k, n in enumerate([12, 5, 9])]
    schema.write_episodes(tmp_path / "rlds", "short", {"train": eps})
    return DataSource(name="short", data_dir=str(tmp_path / "rlds"))


def test_episode_shorter_than_horizon(tmp_path):
    src = _short_dataset(tmp_path)
    with pytest.raises(rlds.BadEpisodeError, match=r"dataset 'short', episode 'ep1', field steps: episode shorter"):
        DataPipeline(pipeline_config([src], tmp_path))
    p = DataPipeline(pipeline_config([src], tmp_path, on_bad_episode="skip"), train=False)
    assert sum(len(b["actions"]) for b in p) == 11 + 8
    assert p.skip_counts() == {"short": {"steps": 1}}


def test_short_episodes_allowed_are_padded(tmp_path):
    src = DataSource(name="short", data_dir=str(_short_dataset(tmp_path).data_dir), allow_short_episodes=True)
    p = DataPipeline(pipeline_config([src], tmp_path), train=False, metadata=True)
    batches = list(p)
    batch = {k: np.concatenate([b[k] for b in batches]) for k in ("episode_id", "action_mask")}
    short = batch["action_mask"][batch["episode_id"] == b"ep1"]
    assert len(short) == 4 and (short.sum(1) == [4, 3, 2, 1]).all()


def test_corrupted_record_names_the_file(branch_data, tmp_path):
    data_dir = tmp_path / "copy"
    shutil.copytree(branch_data.data_dir, data_dir)
    (path,) = (data_dir / "cast_sim" / "1.0.0").glob("cast_sim-train.tfrecord-*")
    raw = bytearray(path.read_bytes())
    raw[len(raw) // 2 : len(raw) // 2 + 64] = bytes(64)
    path.write_bytes(bytes(raw))
    src = DataSource(name="cast_sim", data_dir=str(data_dir))
    expected = rf"dataset 'cast_sim': corrupted record in file .*{path.name} after record \d+"
    with pytest.raises(rlds.CorruptRecordError, match=expected):
        DataPipeline(pipeline_config([src], tmp_path))


def test_undecodable_image_names_dataset_episode_and_step(tmp_path):
    """A valid record whose JPEG bytes are broken: the decode runs after the mix, yet the error names the episode."""
    good = [testing.tagged_episode("sim_office", f"ep{k}", k, 12, seed=k, instructions=["go"]) for k in range(3)]
    broken = list(good[1].images)
    broken[5] = broken[5][: len(broken[5]) // 3]  # truncated JPEG: the header still says JPEG
    bad = schema.hindsight_episode("ep1", "sim_office", broken, good[1].positions, good[1].yaws, ["go"], 0.2)
    schema.write_episodes(tmp_path / "rlds", "broken", {"train": [good[0], bad, good[2]]})
    src = DataSource(name="broken", data_dir=str(tmp_path / "rlds"))
    pipeline = DataPipeline(pipeline_config([src], tmp_path), train=False)
    with pytest.raises(rlds.BadEpisodeError,
                       match=r"dataset 'broken', episode 'ep1', field image: step 5 does not decode \(.*JPEG"):
        list(pipeline)


def test_schema_rejects_inconsistent_episodes():
    ep = testing.tagged_episode("sim_office", "e", 0, 10)
    with pytest.raises(ValueError, match=r"episode 'x', field position: shape \(9, 2\), expected \(10, 2\)"):
        schema.hindsight_episode("x", "sim_office", ep.images, ep.positions[:9], ep.yaws, (), 0.2)
    with pytest.raises(ValueError, match=r"field image: step 3 is observed but has no image"):
        images = [*ep.images[:3], b"", *ep.images[4:]]
        schema.hindsight_episode("x", "sim_office", images, ep.positions, ep.yaws, (), 0.2)
    bad = ep.positions.copy()
    bad[2, 0] = np.nan
    with pytest.raises(ValueError, match=r"field position: NaN or inf at steps \[2\]"):
        schema.hindsight_episode("x", "sim_office", ep.images, bad, ep.yaws, (), 0.2)
    off = np.zeros((9, 2))
    with pytest.raises(ValueError, match="row 0 must be the pose at branch frame 4"):
        schema.counterfactual_episode(ep, start=0, branch_frame=4, counterfactual_positions=off, instruction="a",
                                      atomic_command="turn left", counterfactual_index=0)
    with pytest.raises(ValueError, match="atomic_command: 'spin' is not one of"):
        schema.atomic_episode(ep, start=0, end=5, command="spin")
    with pytest.raises(ValueError, match="observed on a prefix"):  # an observed frame after a future pose
        schema.Episode("x", "sim_office", "hindsight", [*ep.images[:3], b"", ep.images[4]], ep.positions[:5],
                       ep.yaws[:5], [True, True, True, False, True], (), 0.2)


def test_windows_keep_the_sources_future_poses_unobserved():
    ep = testing.tagged_episode("sim_office", "e", 0, 10)
    window = schema.hindsight_episode("w", "sim_office", ep.images[2:5], ep.positions[2:5], ep.yaws[2:5], ("a",), 0.2,
                                      future_positions=ep.positions[5:8], future_yaws=ep.yaws[5:8])
    assert window.observed.tolist() == [True] * 3 + [False] * 3 and window.images[3:] == [b""] * 3
    np.testing.assert_array_equal(window.positions, ep.positions[2:8])
    segment = schema.atomic_episode(ep, start=6, end=7, command="go forward", future=8)  # the source ends first
    assert segment.observed.tolist() == [True, True, False, False]
    np.testing.assert_array_equal(segment.positions, ep.positions[6:10])


def test_tokenizer_must_match_the_chunks(branch_data, tmp_path, spm_model_path):
    from cast_jax.data.batches import TokenizerSpec
    from cast_jax.tokenizers import BinActionTokenizer

    spec = TokenizerSpec(spm_model_path, BinActionTokenizer(16, 4, 2, 600))
    src = DataSource(name="cast_sim", data_dir=str(branch_data.data_dir))
    with pytest.raises(ValueError, match=r"dataset 'cast_sim': chunks of \(horizon, dim\) \(8, 2\).*expects \(4, 2\)"):
        DataPipeline(pipeline_config([src], tmp_path), tokenizer=spec)
