"""End to end: RLDS -> DataPipeline -> model-ready batches (alignment, counterfactuals, mixing, sharding)."""

from __future__ import annotations

import collections
import dataclasses
import itertools

import numpy as np
import pytest
from data_helpers import CF_BRANCH_FRAME, CF_START, IMAGE, cast_source, hand_targets, pipeline_config

from cast_jax.data import testing
from cast_jax.data.batches import TokenizerSpec
from cast_jax.data.config import DataSource, Normalization, TrajectoryConfig
from cast_jax.data.pipeline import DataPipeline
from cast_jax.data.schema import Branch
from cast_jax.tokenizers import BinActionTokenizer, VocabLayout

H = 8


def all_batches(pipeline: DataPipeline) -> list[dict]:
    return list(pipeline)


def concat(batches: list) -> dict:
    """Pipeline batches (frame dicts, or VLABatches) -> one dict of the concatenated fields."""
    rows = [b if isinstance(b, dict) else {k: v for k, v in vars(b).items() if v is not None} for b in batches]
    return {k: np.concatenate([b[k] for b in rows]) for k in rows[0]}


def token_spec(spm_model_path: str, horizon: int = H, dim: int = 2) -> TokenizerSpec:
    layout = VocabLayout(base_size=512, num_action_tokens=64)
    action = BinActionTokenizer(64, horizon, dim, layout.first_action_id)
    return TokenizerSpec(spm_model=spm_model_path, action=action, max_prefix_len=24)


def test_gnm_round_trip_alignment_and_targets(gnm_data, tmp_path, spm_model_path):
    """Every image is the frame of its pose; every target is the hand-computed rotated, scaled delta."""
    src = DataSource(name="gnm", data_dir=str(gnm_data.data_dir), split="train", allow_empty_instruction=True)
    spec = token_spec(spm_model_path)
    p = DataPipeline(pipeline_config([src], tmp_path), tokenizer=spec, train=False, metadata=True)
    batch = concat(all_batches(p))
    expected_frames = sum(len(t.positions) - 1 for t in gnm_data.truth.values()
                          if t.episode_id in {e.decode() for e in batch["episode_id"]})
    assert len(batch["image"]) == expected_frames  # every frame with a next pose, none twice
    for i in range(len(batch["image"])):
        truth = gnm_data.truth[batch["episode_id"][i].decode()]
        t = int(batch["frame_index"][i])
        assert testing.decode_frame_tag(batch["image"][i]) == (truth.tag, t)
        want, mask = hand_targets(truth.positions, truth.yaws, t, H, 0.25 if truth.dataset_name == "recon" else 0.2)
        np.testing.assert_array_equal(batch["action_mask"][i], mask)
        np.testing.assert_allclose(batch["actions"][i][mask], want[mask], atol=1e-4)
        assert (batch["actions"][i][~mask] == 0).all()
        # The action tokens are the bins of these targets; padded steps carry no loss.
        first = int(np.argmax(batch["mask_ar"][i]))  # the suffix starts right after BOS + prompt + newline
        ids = batch["tokens"][i, first : first + 2 * H]
        np.testing.assert_array_equal(ids, spec.action.encode(batch["actions"][i]))
        np.testing.assert_array_equal(batch["loss_mask"][i, first : first + 2 * H], np.repeat(mask, 2))
        assert batch["loss_mask"][i, first + 2 * H]  # EOS
    assert batch["image"].dtype == np.uint8 and batch["image"].shape[1:] == (*IMAGE, 3)
    assert (batch["branch_id"] == Branch.HINDSIGHT).all()


@pytest.mark.parametrize("label_frames", [0, 2, None])
def test_counterfactual_samples(branch_data, tmp_path, label_frames):
    """Frame b yields exactly the counterfactual chunk; no sample where the observation is not real."""
    src = cast_source(branch_data.data_dir, branches=("counterfactual",))
    traj = TrajectoryConfig(horizon=H, counterfactual_label_frames=label_frames)
    cfg = pipeline_config([src], tmp_path, trajectory=traj)
    batch = concat(all_batches(DataPipeline(cfg, train=False, metadata=True)))
    b = CF_BRANCH_FRAME - CF_START  # local index of the branch frame
    per_episode = collections.defaultdict(set)
    by_id = {e.episode_id: e for e in branch_data.counterfactuals}
    for i, eid in enumerate(batch["episode_id"]):
        ep = by_id[eid.decode()]
        t = int(batch["frame_index"][i])
        per_episode[ep.episode_id].add(t)
        assert ep.observed[t]
        source = branch_data.sources[ep.source_episode_id]
        assert testing.decode_frame_tag(batch["image"][i]) == (int(source.episode_id[2:]), CF_START + t)
        assert batch["instruction"][i].decode() == ep.instructions[0]
        want, mask = hand_targets(ep.positions, ep.yaws, t, H, 0.2)
        assert mask.all()  # the counterfactual ending always covers the horizon
        np.testing.assert_allclose(batch["actions"][i], want, atol=1e-4)
        if t == b:  # the chunk at b is exactly the counterfactual path
            cf_deltas = np.diff(ep.positions[b:], axis=0)
            c, s = np.cos(ep.yaws[b]), np.sin(ep.yaws[b])
            dx, dy = cf_deltas[:, 0], cf_deltas[:, 1]
            rotated = np.stack([c * dx + s * dy, -s * dx + c * dy], -1)
            np.testing.assert_allclose(batch["actions"][i], rotated / 0.2, atol=1e-4)
    first = 0 if label_frames is None else max(0, b - label_frames)
    for eid in by_id:
        assert per_episode[eid] == set(range(first, b + 1))
    assert (batch["branch_id"] == Branch.COUNTERFACTUAL).all()


def test_two_branches_mixed_half_half_share_statistics(branch_data, tmp_path):
    sources = [cast_source(branch_data.data_dir, branches=(b,), weight=1.0, stats_group="cast_sim")
               for b in ("hindsight", "counterfactual")]
    cfg = pipeline_config(sources, tmp_path, batch_size=100, normalization=Normalization.BOUNDS, seed=3)
    p = DataPipeline(cfg)
    assert list(p.statistics) == ["cast_sim"]
    assert p.dataset_names == ["cast_sim/hindsight", "cast_sim/counterfactual"]
    stats = p.statistics["cast_sim"]
    hind = sum(len(e) - 1 for e in branch_data.sources.values())
    cf = len(branch_data.counterfactuals) * (CF_BRANCH_FRAME - CF_START + 1)
    assert stats.frames_per_source == {"cast_sim/hindsight": hind, "cast_sim/counterfactual": cf}
    ids = np.concatenate([next(p)["dataset_id"] for _ in range(20)])
    n = len(ids)
    frac = (ids == 1).mean()
    assert abs(frac - 0.5) < 4 * np.sqrt(0.25 / n)  # 4 sigma
    # Both branches are normalized with the one shared set of statistics.
    c0, s0 = p.normalization(0).center, p.normalization(0).scale
    c1, s1 = p.normalization(1).center, p.normalization(1).scale
    np.testing.assert_array_equal(c0, c1)
    np.testing.assert_array_equal(s0, s1)
    np.testing.assert_allclose(c0, (stats.p01 + stats.p99) / 2, rtol=1e-6)
    # BOUNDS maps p01..p99 to [-1, 1]: about 1% clips at each end, reported per dataset.
    for fractions in p.clip_fractions().values():
        assert all(0 < f < 0.05 for f in fractions)


def test_balance_by_size(branch_data, tmp_path):
    sources = [cast_source(branch_data.data_dir, branches=(b,), stats_group="g") for b in ("hindsight", "atomic")]
    p = DataPipeline(pipeline_config(sources, tmp_path, balance_by_size=True))
    sizes = np.array([p.statistics["g"].frames_per_source[n] for n in p.dataset_names], float)
    np.testing.assert_allclose(p.mixture_probabilities, sizes / sizes.sum())


def test_two_hosts_read_disjoint_parts_covering_the_dataset(branch_data, tmp_path):
    src = cast_source(branch_data.data_dir, branches=("hindsight",))
    cfg = pipeline_config([src], tmp_path)
    seen = []
    for index in (0, 1):
        p = DataPipeline(cfg, process_index=index, process_count=2, train=False, metadata=True)
        batch = concat(all_batches(p))
        seen.append({(e.decode(), int(t)) for e, t in zip(batch["episode_id"], batch["frame_index"], strict=True)})
        assert len(seen[-1]) == len(batch["episode_id"])  # no duplicates within a host
    assert seen[0] and seen[1] and not seen[0] & seen[1]
    everything = DataPipeline(cfg, train=False, metadata=True)
    full = concat(all_batches(everything))
    pairs = zip(full["episode_id"], full["frame_index"], strict=True)
    assert seen[0] | seen[1] == {(e.decode(), int(t)) for e, t in pairs}
    # The hosts' episodes are disjoint too (split by records, i.e. whole episodes).
    assert not {e for e, _ in seen[0]} & {e for e, _ in seen[1]}


def test_training_stream_is_deterministic_and_resumable(branch_data, tmp_path):
    src = cast_source(branch_data.data_dir)
    cfg = pipeline_config([src], tmp_path, seed=5)
    a = DataPipeline(cfg, metadata=True)
    first = [next(a) for _ in range(3)]
    path = a.save_state(str(tmp_path / "ckpt" / "data"))
    after = [next(a) for _ in range(3)]
    b = DataPipeline(cfg, metadata=True, statistics=a.statistics_json()["groups"])
    np.testing.assert_array_equal(next(b)["episode_id"], first[0]["episode_id"])  # same seed, same stream
    b.restore_state(path)
    for want in after:
        got = next(b)
        for k in ("episode_id", "frame_index", "image", "actions"):
            np.testing.assert_array_equal(got[k], want[k])


def test_instruction_sampling_uses_every_non_empty_label(branch_data, tmp_path):
    src = cast_source(branch_data.data_dir, branches=("hindsight",))
    p = DataPipeline(pipeline_config([src], tmp_path, batch_size=64), metadata=True)
    seen = collections.defaultdict(collections.Counter)
    per_frame = collections.defaultdict(set)
    for batch in itertools.islice(p, 12):  # ~8 epochs
        for e, t, s in zip(batch["episode_id"], batch["frame_index"], batch["instruction"], strict=True):
            seen[e.decode()][s.decode()] += 1
            per_frame[e, int(t)].add(s)
    # A frame seen in several epochs is not tied to one draw.
    assert max(len(v) for v in per_frame.values()) == 2
    for eid, counts in seen.items():
        labels = [x for x in branch_data.sources[eid].instructions if x]
        assert set(counts) <= set(labels) and "" not in counts
        if sum(counts.values()) >= 30:
            assert set(counts) == set(labels)


def test_observation_window_and_augmentation(branch_data, tmp_path):
    src = cast_source(branch_data.data_dir, branches=("counterfactual",))
    # Random crops only: flat colours survive them, colour jitter would move the tags.
    frames = dataclasses.replace(pipeline_config([src], tmp_path).frames, augment=True, brightness=0, contrast=0,
                                 saturation=0, hue=0, crop_scale=(0.3, 0.6))
    cfg = pipeline_config([src], tmp_path, trajectory=TrajectoryConfig(horizon=H, window=3), frames=frames)
    batch = next(DataPipeline(cfg, metadata=True))
    assert batch["image"].shape == (8, 3, *IMAGE, 3) and batch["image_mask"].shape == (8, 3)
    for i in range(8):
        t = int(batch["frame_index"][i])
        for w in range(3):
            tt = t - 2 + w
            assert batch["image_mask"][i, w] == (tt >= 0)
            if tt >= 0:
                _, frame = testing.decode_frame_tag(batch["image"][i, w])
                assert frame == CF_START + tt
            else:
                assert (batch["image"][i, w] == 0).all()


def test_bridge_standardize(tmp_path, spm_model_path):
    rng = np.random.default_rng(0)
    episodes = []
    for k in range(4):
        actions = rng.normal(0, 0.02, (10 + k, 7)).astype(np.float32)
        actions[:, 6] = rng.integers(0, 2, len(actions))
        episodes.append(testing.bridge_episode(k, actions, f"put the carrot in pot {k}"))
    testing.write_bridge_dataset(tmp_path / "rlds", episodes)
    src = DataSource(name="bridge_dataset", data_dir=str(tmp_path / "rlds"), standardize="bridge")
    cfg = pipeline_config([src], tmp_path, trajectory=TrajectoryConfig(horizon=4), normalization=Normalization.NORMAL)
    p = DataPipeline(cfg, tokenizer=token_spec(spm_model_path, horizon=4, dim=7), train=False, metadata=True)
    stats = p.statistics["bridge_dataset"]
    center, scale = p.normalization(0).center, p.normalization(0).scale
    assert center[6] == 0 and scale[6] == 1  # the gripper is never normalized
    batch = concat(all_batches(p))
    for i in range(len(batch["image"])):
        tag, t = testing.decode_frame_tag(batch["image"][i])
        raw = np.asarray([s["action"] for s in episodes[tag]["steps"]])
        m = batch["action_mask"][i]
        want = raw[t : t + 4]
        np.testing.assert_allclose(batch["actions"][i][m] * scale + center, want, atol=1e-5)
        normal = (want[:, :6] - stats.mean[:6]) / stats.std[:6]
        np.testing.assert_allclose(batch["actions"][i][m][:, :6], normal, atol=1e-4)
    assert len(batch["image"]) == sum(10 + k for k in range(4))


def test_a_branch_absent_from_a_split_is_skipped_not_waited_for(branch_data, tmp_path):
    """Held-out batches are drawn like training ones (repeated, mixed); a split without one of the mixture's
    branches (a small val split with no counterfactual episode) yields the other branches instead of
    filtering an endless repeat for a match."""
    import threading

    from cast_jax.data import schema

    root = tmp_path / "data"
    hindsight = list(branch_data.sources.values())
    schema.write_episodes(root, "cast_sim", {"train": [*hindsight[:4], *branch_data.counterfactuals],
                                             "val": hindsight[4:]})
    sources = [cast_source(root, branches=(b,), stats_group="g") for b in ("hindsight", "counterfactual")]
    stats = DataPipeline(pipeline_config(sources, tmp_path)).statistics
    held_out = [dataclasses.replace(s, split="val") for s in sources]
    pipeline = DataPipeline(pipeline_config(held_out, tmp_path), statistics=stats)
    found: list = []
    reader = threading.Thread(target=lambda: found.extend(next(pipeline) for _ in range(3)), daemon=True)
    reader.start()
    reader.join(timeout=120)
    assert len(found) == 3, "the held-out stream waited for a branch the split does not have"
    assert all((batch["dataset_id"] == 0).all() for batch in found)


def test_held_chunk_ends_stand_still_and_train(gnm_data, tmp_path, spm_model_path):
    """chunk_end="hold": past an episode's last pose the robot stays put, so every step of every chunk is a
    zero-delta target with loss (the last frame's chunk is all zeros: stop), and the real steps are unchanged."""
    from cast_jax.data.config import TrajectoryConfig

    src = DataSource(name="gnm", data_dir=str(gnm_data.data_dir), split="train", allow_empty_instruction=True)
    spec = token_spec(spm_model_path)
    held = DataPipeline(pipeline_config([src], tmp_path, trajectory=TrajectoryConfig(horizon=H, chunk_end="hold")),
                        tokenizer=spec, train=False, metadata=True)
    batch = concat(all_batches(held))
    expected_frames = sum(len(t.positions) for t in gnm_data.truth.values()
                          if t.episode_id in {e.decode() for e in batch["episode_id"]})
    assert len(batch["image"]) == expected_frames  # the last frame of each episode trains too
    assert batch["action_mask"].all()
    last_seen = 0
    for i in range(len(batch["image"])):
        truth = gnm_data.truth[batch["episode_id"][i].decode()]
        t = int(batch["frame_index"][i])
        want, mask = hand_targets(truth.positions, truth.yaws, t, H, 0.25 if truth.dataset_name == "recon" else 0.2)
        np.testing.assert_allclose(batch["actions"][i][mask], want[mask], atol=1e-4)
        assert (batch["actions"][i][~mask] == 0).all()
        last_seen += int(t == len(truth.positions) - 1)
        first = int(np.argmax(batch["mask_ar"][i]))
        assert batch["loss_mask"][i, first: first + 2 * H + 1].all()  # every action token and EOS
    assert last_seen == len({e.decode() for e in batch["episode_id"]})
    with pytest.raises(ValueError, match="chunk_end must be one of"):
        TrajectoryConfig(chunk_end="repeat")


@pytest.mark.parametrize("autotune", [False, True])
def test_autotuning_is_off_unless_asked_for(branch_data, tmp_path, autotune):
    cfg = pipeline_config([cast_source(branch_data.data_dir, branches=("hindsight",))], tmp_path, autotune=autotune)
    options = DataPipeline(cfg).tf_dataset.options()
    assert options.autotune.enabled is autotune
    assert options.deterministic and options.threading.private_threadpool_size == cfg.num_threads
