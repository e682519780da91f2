"""--config resolution and overrides: names, variants, typed overrides, and the errors for bad ones."""

from __future__ import annotations

import pytest

from cast_jax import demo
from cast_jax.errors import ConfigError
from cast_jax.train.config_loading import config_from_args, load_config, split_config_args


def test_nav_is_the_papers_run():
    c = load_config("nav")
    assert (c.batch_size, c.num_steps, c.optimizer.lr) == (384, 40_000, 1e-4)
    assert (c.actions.num_bins, c.actions.horizon, c.actions.dim) == (128, 8, 2)
    assert c.model.variant == "3b-224" and c.model.pretrained
    assert set(c.data.branch_weights) == {"hindsight", "counterfactual", "atomic"}
    assert all(c.data.branch_weights[b] > 0 for b in ("hindsight", "counterfactual", "atomic"))


def test_standard_variant_uses_hindsight_labels_only():
    w = load_config("nav:standard").data.branch_weights
    assert w.hindsight > 0 and w.counterfactual == 0 and w.atomic == 0


def test_manip_is_bridge_with_512_bins():
    c = load_config("manip")
    assert (c.actions.num_bins, c.batch_size, c.num_steps) == (512, 512, 60_000)


def test_path_works_like_a_name(tmp_path):
    path = tmp_path / "mine.py"
    path.write_text("import ml_collections\n\ndef get_config():\n    return ml_collections.ConfigDict({'a': 1})\n")
    assert load_config(str(path)).a == 1
    with pytest.raises(ConfigError, match="takes no variant"):
        load_config(f"{path}:tiny")


def test_overrides_are_typed_by_the_field():
    c = config_from_args("nav:tiny", [("optimizer.lr", "3e-4"), ("num_steps", "7"), ("metrics.tensorboard", "true"),
                                      ("workdir", "123"), ("optimizer.grad_clip", "2")])
    assert c.optimizer.lr == 3e-4 and c.num_steps == 7 and c.metrics.tensorboard is True
    assert c.workdir == "123" and c.optimizer.grad_clip == 2.0 and isinstance(c.optimizer.grad_clip, float)


def test_unknown_config_name_lists_the_known_ones():
    with pytest.raises(ConfigError, match=r"unknown config 'navv'.*known configs: .*nav"):
        load_config("navv")


def test_unknown_variant():
    with pytest.raises(ValueError, match="unknown variant 'tinyy'"):
        load_config("nav:tinyy")


@pytest.mark.parametrize("key, value, message", [
    ("optimizer.lrr", "1", r"unknown field 'lrr'.*lr"),
    ("optimiser.lr", "1", r"no section 'optimiser'"),
    ("num_steps", "many", r"--config.num_steps=many: expected int, got str"),
])
def test_bad_overrides_name_the_key(key, value, message):
    with pytest.raises(ConfigError, match=message):
        config_from_args("nav:tiny", [(key, value)])


def test_split_config_args():
    spec, overrides, rest = split_config_args(["--config=nav:tiny", "--config.seed=3", "--config.workdir", "/w",
                                               "--dry_run"])
    assert spec == "nav:tiny" and overrides == [("seed", "3"), ("workdir", "/w")] and rest == ["--dry_run"]


def test_a_leading_tilde_is_expanded_in_every_string_field(monkeypatch, tmp_path):
    monkeypatch.setenv("HOME", str(tmp_path))
    c = config_from_args("nav:demo", [("tokenizer.train_corpus", "~/x.txt"), ("workdir", "~")])
    assert c.tokenizer.train_corpus == str(tmp_path / "x.txt") and c.workdir == str(tmp_path)
    assert c.cache_dir == str(tmp_path / ".cache/cast_jax")
    assert c.data.data_dir == str(tmp_path / ".cache/cast_jax/demo/v7_n60_s0_px64_a800_demo/augmented/tfds")
    assert c.data.data_dir == str(demo.data_root(c) / "augmented" / "tfds")  # where the demo caches its data

    path = tmp_path / "refs.py"
    path.write_text("import ml_collections\n\ndef get_config():\n"
                    "    c = ml_collections.ConfigDict({'a': '~/a', 'keep': 'x~/y', 'other': '~user/z'})\n"
                    "    c.inner = ml_collections.ConfigDict({'b': c.get_ref('a')})\n"
                    "    return c\n")
    c = config_from_args(str(path), [])
    assert c.a == c.inner.b == str(tmp_path / "a")
    with c.unlocked():
        c.a = "/elsewhere"
    assert c.inner.b == "/elsewhere"  # still one reference
    assert (c.keep, c.other) == ("x~/y", "~user/z")  # only ``~`` and ``~/...``: not inside, not another user's


def test_counterfactual_label_frames_reaches_the_pipeline():
    """The whole prefix by default (the paper's choice); an override narrows it to the frames before the branch."""
    from cast_jax.tasks import pipeline_stream

    def trajectory(overrides):
        c = config_from_args("nav:tiny", overrides)
        return pipeline_stream.vla_pipeline_config(c, split="train", batch_size=8, image_size=28, horizon=8).trajectory

    assert trajectory([]).counterfactual_label_frames is None
    assert trajectory([("data.counterfactual_label_frames", "1")]).counterfactual_label_frames == 1
    with pytest.raises(ConfigError, match=r"counterfactual_label_frames=one: expected int"):
        config_from_args("nav:tiny", [("data.counterfactual_label_frames", "one")])
