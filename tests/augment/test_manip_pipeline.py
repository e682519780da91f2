"""`python -m cast_jax.augment --config=augment:manip` end to end at tiny scale: tabletop demonstrations and a
one-step manipulation atomic policy in, a CAST dataset with per-step actions out, which the trainer's
`cast_manip` input pipeline (configs/manip.py) reads with its original and counterfactual branches; a rerun
redoes nothing."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from cast_jax.augment.__main__ import main
from cast_jax.augment.manip import policy_action, read_episodes
from cast_jax.augment.stages import derived_seed
from cast_jax.data.schema import BRANCH_NAMES
from cast_jax.tabletop import goals
from cast_jax.tabletop.dataset import write_dataset
from cast_jax.tabletop.scene import scene_from_dict

pytestmark = pytest.mark.slow

IMAGE = 32


@pytest.fixture(scope="module")
def manip_run(tmp_path_factory) -> dict[str, Path]:
    from cast_jax.train.loop import train
    from configs.atomic import get_config
    from tests.atomic.conftest import tiny_model_config

    root = tmp_path_factory.mktemp("manip_augment")
    src = write_dataset(root / "src", 3, val_episodes=1, image_size=IMAGE)
    config = get_config("manip_tiny")
    small = tiny_model_config(input_size=(IMAGE, IMAGE), image_size=(IMAGE, IMAGE), horizon=1, action_dim=7,
                              command_encoder="text", denoiser="mlp", max_command_bytes=48).to_dict()
    config.model.update({k: tuple(v) if isinstance(v, list) else v for k, v in small.items() if k in config.model})
    config.data.tabletop.episodes, config.data.tabletop.val_episodes, config.data.tabletop.image_size = 2, 0, IMAGE
    config.data.eval_split = ""
    config.data.shuffle_buffer, config.data.num_threads = 100, 1
    config.workdir, config.cache_dir = str(root / "atomic"), str(root / "cache")
    config.batch_size, config.num_steps, config.save_interval, config.log_interval = 4, 1, 1, 1
    config.optimizer.warmup_steps = 0
    config.checkpoint.async_save = False
    train(config)
    return {"src": src, "atomic": root / "atomic", "out": root / "out", "root": root}


def _args(run: dict[str, Path]) -> list[str]:
    return ["--config=augment:manip", f"--config.src={run['src']}", f"--config.out={run['out']}",
            f"--config.atomic_policy={run['atomic']}", "--config.progress=false",
            "--config.counterfactual_prefix=4"]


def test_tabletop_demos_become_a_cast_dataset_the_trainer_reads(manip_run, capsys) -> None:
    from cast_jax.data.pipeline import DataPipeline
    from cast_jax.policies import AtomicPolicy
    from cast_jax.tasks.pipeline_stream import vla_pipeline_config
    from cast_jax.train.config_loading import config_from_args

    assert main(_args(manip_run)) == 0
    printed = capsys.readouterr().out
    out = manip_run["out"]
    report = json.loads((out / "report.json").read_text())
    stages = report["stages"]
    assert stages["ingest"]["kept"] == 4 and stages["counterfactual"]["tasks"] > 0, stages
    assert stages["actions"]["kept"] == stages["counterfactual"]["tasks"]
    assert report["label_accuracy"]["counterfactual_tasks"]["accuracy"] == 1.0  # the oracle is exact
    episodes = report["episodes"]
    assert episodes["hindsight"] == 4 and episodes["counterfactual"] == stages["actions"]["kept"]
    assert episodes["atomic"] == stages["decompose"]["segments"] and episodes["val"] > 0
    assert "counterfactual: decision_points" in printed

    # Each original keeps its source split (keep_source_split), so a Standard arm holds out the same ones.
    import tensorflow_datasets as tfds

    builder = tfds.builder_from_directory(str(out / "tfds" / "cast_augmented" / "1.0.0"))
    originals = {split: sorted(m["file_path"].decode() for m in tfds.as_numpy(
        builder.as_dataset(split=split).map(lambda e: e["episode_metadata"])) if m["branch"] == b"hindsight")
        for split in ("train", "val")}
    source_builder = tfds.builder_from_directory(str(manip_run["src"] / "tfds" / "tabletop" / "1.0.0"))
    assert originals == {split: sorted(m["file_path"].decode() for m in tfds.as_numpy(
        source_builder.as_dataset(split=split).map(lambda e: e["episode_metadata"]))) for split in ("train", "val")}

    # Every counterfactual row: another task the scene affords, its action the atomic policy's, reproducibly.
    scenes = json.loads((manip_run["src"] / "scenes.json").read_text())
    source, _ = read_episodes(config_from_args("augment:manip", [("src", str(manip_run["src"]))]), manip_run["src"])
    policy = AtomicPolicy.load(str(manip_run["atomic"]))
    rows = [json.loads(line) for line in (out / "rows" / "actions.jsonl").read_text().splitlines()]
    for row in rows:
        scene = scene_from_dict(scenes[row["episode"]]["scene"])
        assert goals.describe(scene, goals.parse(scene, row["task"])) == row["task"]
        assert row["task"] != source[row["episode"]].instruction
        again = policy_action(policy, source[row["episode"]], row["frame"], row["subtask"],
                              derived_seed(0, "action", row["key"]))
        np.testing.assert_allclose(again, row["action"], rtol=1e-5, atol=1e-6)

    # The trainer's manipulation pipeline (configs/manip.py, standardizer cast_manip) reads it.
    config = config_from_args("manip", [("data.data_dir", str(out / "tfds")), ("data.datasets", "cast_augmented"),
                                        ("cache_dir", str(manip_run["root"] / "cache")),
                                        ("data.shuffle_buffer", "64"), ("data.num_threads", "1")])
    pipeline_config = vla_pipeline_config(config, split="train", batch_size=16, image_size=IMAGE, horizon=1)
    pipeline = DataPipeline(pipeline_config, train=True)
    assert pipeline.dataset_names == ["cast_augmented/hindsight", "cast_augmented/counterfactual"]
    counts = np.zeros(len(BRANCH_NAMES), int)
    for _, batch in zip(range(8), pipeline, strict=False):
        assert batch["actions"].shape[1:] == (1, 7) and np.isfinite(batch["actions"]).all()
        counts += np.bincount(np.asarray(batch["branch_id"]), minlength=len(BRANCH_NAMES))
    assert counts[0] > 0 and counts[1] > 0, counts

    # A rerun resumes: every row and answer is found, nothing is written again.
    assert main(_args(manip_run)) == 0
    printed = capsys.readouterr().out
    assert "vlm: 0 requests sent" in printed and "rows written: 0" in printed
