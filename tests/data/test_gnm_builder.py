"""The GNM builder: aligned episodes, metadata, deterministic split, and the `tfds build` command."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import tensorflow_datasets as tfds
from data_helpers import GNM_LENGTHS, IMAGE, build_gnm, hand_targets

from cast_jax.data import testing
from cast_jax.data.config import DataSource
from cast_jax.data.pipeline import DataPipeline
from data_pipelines.gnm.gnm_dataset_builder import is_val


def _episodes(builder, split):
    return list(tfds.as_numpy(builder.as_dataset(split=split)))


def test_episodes_align_images_and_poses(gnm_data):
    n_train = gnm_data.builder.info.splits["train"].num_examples
    n_val = gnm_data.builder.info.splits["val"].num_examples
    assert n_train + n_val == sum(len(v) for v in GNM_LENGTHS.values()) and n_val > 0
    for split in ("train", "val"):
        for ep in _episodes(gnm_data.builder, split):
            meta = ep["episode_metadata"]
            truth = gnm_data.truth[meta["episode_id"].decode()]
            assert meta["dataset_name"].decode() == truth.dataset_name
            assert meta["waypoint_spacing"] == pytest.approx(0.25 if truth.dataset_name == "recon" else 0.2)
            assert meta["file_path"].decode().endswith(truth.episode_id)
            assert meta["branch"] == b"hindsight" and len(meta["instructions"]) == 0
            steps = list(ep["steps"])
            assert len(steps) == len(truth.positions)
            for i, s in enumerate(steps):
                image = tf_decode(s["observation"]["image"])
                assert image.shape == (*IMAGE, 3)
                assert testing.decode_frame_tag(image) == (truth.tag, i)
                np.testing.assert_allclose(s["observation"]["position"], truth.positions[i], rtol=1e-6)
                np.testing.assert_allclose(s["observation"]["yaw"], truth.yaws[i], rtol=1e-6)
            assert is_val(truth.dataset_name, truth.name, 0, 0.3) == (split == "val")


def tf_decode(data: bytes) -> np.ndarray:
    import tensorflow as tf

    return tf.io.decode_image(data, channels=3).numpy()


def test_split_is_deterministic_and_stable():
    names = [f"traj_{i}" for i in range(2000)]
    val = [n for n in names if is_val("recon", n, 7, 0.1)]
    assert val == [n for n in names if is_val("recon", n, 7, 0.1)]
    assert abs(len(val) / len(names) - 0.1) < 0.03
    assert val != [n for n in names if is_val("recon", n, 8, 0.1)]  # the seed matters


def test_yaw_column_and_resizing(tmp_path):
    truth = testing.write_gnm_folders(tmp_path / "raw", {"go_stanford": [9]}, image_size=(48, 64), yaw_column=True)
    builder = build_gnm(tmp_path / "raw", tmp_path / "out", val_fraction=0.0)
    (ep,) = _episodes(builder, "train")
    steps = list(ep["steps"])
    np.testing.assert_allclose([s["observation"]["yaw"] for s in steps], truth[0].yaws, rtol=1e-6)
    for i, s in enumerate(steps):
        image = tf_decode(s["observation"]["image"])
        assert image.shape == (*IMAGE, 3) and testing.decode_frame_tag(image) == (0, i)


@pytest.mark.slow
def test_tfds_build_command_round_trip(tmp_path):
    """GNM folders -> `tfds build` -> pipeline: images match poses, targets match the hand computation."""
    truth = {t.episode_id: t for t in testing.write_gnm_folders(tmp_path / "raw", {"sacson": [12, 10]}, seed=3)}
    tfds_cli = Path(sys.executable).parent / "tfds"
    builder_dir = Path(__file__).resolve().parents[2] / "data_pipelines" / "gnm"
    subprocess.run([str(tfds_cli), "build", str(builder_dir), f"--manual_dir={tmp_path / 'raw'}",
                    f"--data_dir={tmp_path / 'out'}",
                    '--config={"name": "img32", "image_height": 32, "image_width": 32, "val_fraction": 0.0}'],
                   check=True, capture_output=True, cwd=tmp_path)
    from data_helpers import pipeline_config

    src = DataSource(name="gnm/img32", data_dir=str(tmp_path / "out"), allow_empty_instruction=True)
    p = DataPipeline(pipeline_config([src], tmp_path), train=False, metadata=True)
    count = 0
    for batch in p:
        for i in range(len(batch["image"])):
            t = int(batch["frame_index"][i])
            tr = truth[batch["episode_id"][i].decode()]
            assert testing.decode_frame_tag(batch["image"][i]) == (tr.tag, t)
            want, mask = hand_targets(tr.positions, tr.yaws, t, 8, 0.255)
            np.testing.assert_allclose(batch["actions"][i][mask], want[mask], atol=1e-4)
            count += 1
    assert count == 11 + 9
