"""The input pipeline: RLDS sources -> model-ready batches.

Stage order (each stage is a module of this package)::

    per source:  read this host's records (rlds.host_split) -> keep wanted branches -> stack steps
                 -> standardize (rlds) -> validate (error, or counted skip) -> targets + masks
                 -> atomic labels (a source with `atomic_command`: only that command's frames)
                 -> normalize with the source's statistics group (statistics) -> training frames
                 (trajectory) -> interleave `episode_buffer` episodes into a frame stream
    all sources: weighted mix (mixture) -> shuffle frames while images are encoded
                 -> decode / resize / augment (frames) -> batch -> tokens and masks (batches)

Statistics are computed once per statistics group over the whole split (every host computes the same
numbers, or reads them from the shared cache), before any host-level sharding.

Resuming: `save_state`/`restore_state` write and read the tf.data iterator with tf.train.Checkpoint
(shuffle buffers included), so a resumed run continues the exact stream. Build the pipeline with the
same config, process index/count and the checkpoint's statistics before restoring.
"""

from __future__ import annotations

import json
import logging
import re
import zlib
from collections.abc import Iterator, Mapping
from typing import Any

import numpy as np
import tensorflow as tf
from tqdm import tqdm

from cast_jax.data import batches, frames, mixture, rlds, statistics, tfdata, trajectory
from cast_jax.data.config import DataSource, Normalization, PipelineConfig, to_dict
from cast_jax.data.normalization import ActionNormalization
from cast_jax.data.schema import BRANCH_NAMES

log = logging.getLogger(__name__)

# TensorFlow's decode errors (JPEG, PNG, unknown format) carry no episode: they happen after the mix.
_IMAGE_DECODE_ERROR = re.compile(r"jpeg|png|gif|bmp|webp|image file format|DecodeImage", re.IGNORECASE)


def _seed(*parts: Any) -> int:
    """A stable 31-bit seed from any parts (Python's hash() is salted per process)."""
    return zlib.crc32(json.dumps(parts, default=str).encode()) & 0x7FFFFFFF


class _Source:
    """One opened source: its builder, standardizer and (once known) normalization."""

    def __init__(self, index: int, spec: DataSource, config: PipelineConfig):
        self.index = index
        self.spec = spec
        self.builder = rlds.open_builder(spec)
        self.standardizer = rlds.get_standardizer(spec.standardize)
        split_name = str(spec.split).split("[")[0]  # "train[:80%]" -> "train"
        if split_name not in self.builder.info.splits:
            raise ValueError(
                f"dataset {spec.display_name!r}: no split {split_name!r} (has {sorted(self.builder.info.splits)})"
            )
        self.split_info = self.builder.info.splits[split_name]  # the whole named split (files, episode count)
        self.unnormalized_dims = tuple(sorted({*self.standardizer.unnormalized_dims, *config.unnormalized_dims}))
        if spec.branches and not self.standardizer.branched:
            raise ValueError(f"dataset {spec.display_name!r}: branches {list(spec.branches)} need the CAST schema, but "
                             f"standardizer {self.standardizer.name!r} reads a layout without branches")
        if spec.atomic_command and self.standardizer.kind != "navigation":
            raise ValueError(f"dataset {spec.display_name!r}: atomic_command needs navigation targets (odometry), "
                             f"but standardizer {self.standardizer.name!r} gives {self.standardizer.kind!r} actions")

    def select_frames(self, traj: dict[str, tf.Tensor], raw_targets: tf.Tensor) -> tuple[dict[str, tf.Tensor],
                                                                                          tf.Tensor | None]:
        """(trajectory, frame mask or None): with `atomic_command`, only that command's samples, labeled by it."""
        command = self.spec.atomic_command
        if not command:
            return traj, None
        mask = trajectory.atomic_frames(traj["position"], traj["yaw"], traj["waypoint_spacing"], raw_targets, command)
        return {**traj, "instructions": tf.constant([command])}, mask

    def fingerprint(self) -> dict[str, Any]:
        info = self.builder.info
        return {
            "name": info.name, "config": info.config_name, "version": str(info.version), "split": str(self.spec.split),
            "branches": sorted(self.spec.branches),
            "files": [statistics.file_fingerprint(str(p)) for p in self.split_info.filepaths],
        }

    def transform_spec(self, config: PipelineConfig) -> dict[str, Any]:
        s = self.standardizer
        return {
            "standardizer": {"name": s.name, "fn": to_dict(s.fn), "kind": s.kind, "dim": s.action_dim},
            "waypoint_spacing": self.spec.waypoint_spacing,
            "horizon": config.trajectory.horizon,
            "counterfactual_label_frames": config.trajectory.counterfactual_label_frames,
            "require_full_chunk": config.trajectory.require_full_chunk,
            "chunk_end": config.trajectory.chunk_end,
            "allow_short_episodes": self.spec.allow_short_episodes,
            "allow_empty_instruction": self.spec.allow_empty_instruction,
            "atomic_command": self.spec.atomic_command,
            "on_bad_episode": config.on_bad_episode,
        }


class DataPipeline:
    """A stream of model-ready batches for one host.

    Args:
      config: the pipeline (sources, transforms, batch size, seed).
      tokenizer: the token layout; None yields batches without tokens (image, image_mask, instruction,
        actions, action_mask, dataset_id, branch_id), e.g. for the atomic policy.
      process_index, process_count: this host's part of every source (disjoint, together complete).
      train: shuffle, repeat, augment; otherwise one ordered pass without augmentation.
      statistics: {stats group: ActionStatistics or its JSON}, e.g. from a checkpoint; missing groups
        are computed (or read from the cache).
      metadata: also return `episode_id` (object) and `frame_index` (int32) per example (not for device).
    """

    def __init__(
        self,
        config: PipelineConfig,
        *,
        tokenizer: batches.TokenizerSpec | None = None,
        process_index: int = 0,
        process_count: int = 1,
        train: bool = True,
        statistics: Mapping[str, statistics.ActionStatistics | Mapping[str, Any]] | None = None,
        metadata: bool = False,
    ):
        self.config = config
        self.process_index = process_index
        self.process_count = process_count
        self.train = train
        self.metadata = metadata
        self.tokenizer_spec = tokenizer
        self._encoder = batches.PromptEncoder(tokenizer) if tokenizer is not None else None
        self._sources = [_Source(i, s, config) for i, s in enumerate(config.sources)]
        self._check_groups()
        if tokenizer is not None:
            want = (tokenizer.action.horizon, tokenizer.action.action_dim)
            for s in self._sources:
                got = (config.trajectory.horizon, s.standardizer.action_dim)
                if got != want:
                    raise ValueError(f"dataset {s.spec.display_name!r}: chunks of (horizon, dim) {got}, but the "
                                     f"action tokenizer expects {want}")
        self.skips = rlds.SkipCounter(self.dataset_names)
        self.statistics = self._load_statistics(statistics or {})
        self._dataset = self._build()
        self._iterator = iter(self._dataset)

    # --- names and specs -------------------------------------------------------------------------

    @property
    def dataset_names(self) -> list[str]:
        """`dataset_id` i names `dataset_names[i]`."""
        return [s.spec.display_name for s in self._sources]

    @property
    def branch_names(self) -> tuple[str, ...]:
        """`branch_id` i names `branch_names[i]` (cast_jax.data.schema.Branch)."""
        return BRANCH_NAMES

    @property
    def tf_dataset(self) -> tf.data.Dataset:
        """Batched frame records before tokenization (image [B, W, h, w, 3] uint8, instruction, ...)."""
        return self._dataset

    def statistics_json(self) -> dict[str, Any]:
        """Statistics and normalization, for checkpoints: feed `["groups"]` back as `statistics=`."""
        return {
            "normalization": self.config.normalization.value,
            "unnormalized_dims": {s.spec.display_name: list(s.unnormalized_dims) for s in self._sources},
            "groups": {g: st.to_json() for g, st in self.statistics.items()},
        }

    def normalization(self, dataset_id: int) -> ActionNormalization:
        """The action-normalization map of source `dataset_id` (its statistics group's, for serving/metrics)."""
        s = self._sources[dataset_id]
        return self.statistics[s.spec.group].normalization(self.config.normalization, s.unnormalized_dims)

    def normalizations(self) -> dict[str, ActionNormalization]:
        """{dataset name: map} in dataset_id order (what checkpoints store as "action_normalization")."""
        return {name: self.normalization(i) for i, name in enumerate(self.dataset_names)}

    def clip_fractions(self) -> dict[str, list[float]]:
        """Per dataset, the [D] fraction of targets outside [-1, 1] after normalization (clipped by tokens)."""
        mode = self.config.normalization.value
        return {s.spec.display_name: self.statistics[s.spec.group].clip_fraction[mode].tolist() for s in self._sources}

    def skip_counts(self) -> dict[str, dict[str, int]]:
        """Episodes skipped so far by this stream, per dataset and failing field."""
        return self.skips.as_dict()

    def _check_groups(self) -> None:
        by_group: dict[str, set[tuple[str, int]]] = {}
        for s in self._sources:
            by_group.setdefault(s.spec.group, set()).add((s.standardizer.kind, s.standardizer.action_dim))
        for g, kinds in by_group.items():
            if len(kinds) > 1:
                raise ValueError(f"statistics group {g!r} mixes target kinds {sorted(kinds)}")

    # --- per-source trajectory stream --------------------------------------------------------------

    def _trajectories(self, source: _Source, *, full: bool, counter: rlds.SkipCounter) -> tf.data.Dataset:
        """Validated standardized trajectories with a per-episode seed. `full`: whole split, in order."""
        cfg = self.config
        spec = source.spec
        split = spec.split if full else rlds.host_split(spec.split, self.process_index, self.process_count)
        shuffle = self.train and not full
        seed = _seed(cfg.seed, spec.display_name, self.process_index)  # hosts draw independently
        ds = rlds.read_episodes(source.builder, split, shuffle=shuffle, seed=seed, num_threads=cfg.num_threads)
        keep = rlds.branch_filter(spec)
        if keep is not None:
            ds = ds.filter(keep)
        fn = source.standardizer.fn
        ds = ds.map(lambda ep: fn(rlds.stack_steps(ep), spec), num_parallel_calls=cfg.num_threads, deterministic=True)
        ds = rlds.validated(
            ds, label=spec.display_name, source_index=source.index, kind=source.standardizer.kind,
            horizon=cfg.trajectory.horizon, allow_short=spec.allow_short_episodes, on_bad=cfg.on_bad_episode,
            counter=counter,
        )
        if not (spec.allow_empty_instruction or spec.atomic_command):  # atomic labels replace instructions
            ds = ds.filter(lambda traj: _has_instruction(traj, source.index, counter))
        if shuffle:
            # Repeat after the filters, so a source that keeps no episode of this split ends instead of filtering
            # forever (a branch absent from a held-out split), and before numbering episodes: every epoch draws
            # new instructions and frames.
            ds = ds.repeat()
        return ds.enumerate().map(
            lambda i, traj: (tf.stack([tf.constant(seed, tf.int64), i]), traj)
        )

    def _targets(self, source: _Source, traj: dict[str, tf.Tensor]) -> tuple[tf.Tensor, tf.Tensor]:
        horizon = self.config.trajectory.horizon
        if source.standardizer.kind == "navigation":
            targets, mask = trajectory.navigation_targets(traj["position"], traj["yaw"], traj["waypoint_spacing"],
                                                          horizon)
            if self.config.trajectory.chunk_end == "hold":  # past the last pose the robot stands still
                targets, mask = tf.where(mask[..., None], targets, 0.0), tf.ones_like(mask)
            return targets, mask
        return trajectory.per_step_targets(traj["action"], horizon)

    # --- statistics --------------------------------------------------------------------------------

    def _load_statistics(self, given: Mapping[str, Any]) -> dict[str, statistics.ActionStatistics]:
        out = {}
        groups: dict[str, list[_Source]] = {}
        for s in self._sources:
            groups.setdefault(s.spec.group, []).append(s)
        for group, members in groups.items():
            if group in given:
                st = given[group]
                is_stats = isinstance(st, statistics.ActionStatistics)
                out[group] = st if is_stats else statistics.ActionStatistics.from_json(st)
            else:
                out[group] = self._group_statistics(group, members)
            st = out[group]
            for s in members:
                if st.frames_per_source.get(s.spec.display_name, 1) == 0:
                    raise ValueError(f"dataset {s.spec.display_name!r}: no training frames in split {s.spec.split!r}")
            log.info("statistics %s: %s", group, statistics.clip_report(st, self.config.normalization))
        return out

    def _group_statistics(self, group: str, members: list[_Source]) -> statistics.ActionStatistics:
        cfg = self.config
        key = statistics.cache_key(
            data=[s.fingerprint() for s in members],
            transform=[{"label": s.spec.display_name, **s.transform_spec(cfg)} for s in members],
        )
        cached = statistics.load_cached(cfg.statistics_dir, key)
        if cached is not None:
            return cached
        counter = rlds.SkipCounter(self.dataset_names)
        labels = [s.spec.display_name for s in members]

        def chunks():
            for k, source in enumerate(members):
                def per_episode(seed, traj, source=source):
                    targets, mask = self._targets(source, traj)
                    train = trajectory.train_frame_mask(traj["observed"], mask, traj["branch_index"], cfg.trajectory)
                    _, selected = source.select_frames(traj, targets)
                    if selected is not None:
                        train &= selected
                    return tf.boolean_mask(targets, train), tf.boolean_mask(mask, train)

                ds = self._trajectories(source, full=True, counter=counter)
                ds = ds.map(per_episode, num_parallel_calls=cfg.num_threads, deterministic=True).prefetch(4)
                ds = ds.with_options(self._options())
                total = source.split_info.num_examples
                desc = f"statistics {source.spec.display_name}"
                for targets, mask in tqdm(self._guarded(iter(ds)), desc=desc, total=total, unit="ep", leave=False):
                    yield k, targets.numpy(), mask.numpy()

        stats = statistics.compute_statistics(
            chunks(), dim=members[0].standardizer.action_dim, source_labels=labels,
            unnormalized_dims=members[0].unnormalized_dims, seed=_seed(cfg.seed, group), key=key,
        )
        path = statistics.save_cached(cfg.statistics_dir, stats)
        skipped = {k: v for k, v in counter.as_dict().items() if v}
        log.info("statistics of %s: %d frames, %d episodes -> %s%s", group, stats.num_frames, stats.num_episodes,
                 path, f"; skipped {skipped}" if skipped else "")
        return stats

    # --- the stream --------------------------------------------------------------------------------

    def _frames(self, source: _Source) -> tf.data.Dataset:
        cfg = self.config
        norm = self.normalization(source.index)
        clip = cfg.clip_actions

        def to_frames(seed, traj):
            targets, mask = self._targets(source, traj)
            traj, selected = source.select_frames(traj, targets)
            targets = norm.normalize(targets)
            if clip:
                targets = tf.clip_by_value(targets, -1.0, 1.0)
            targets = tf.where(mask[..., None], targets, 0.0)  # padded steps are exactly 0 after normalizing
            out = trajectory.frames_of_trajectory(
                traj, targets, mask, cfg.trajectory, seed, allow_empty_instruction=source.spec.allow_empty_instruction,
                frame_mask=selected,
            )
            out["dataset_id"] = tf.fill(tf.shape(out["frame_index"]), tf.constant(source.index, tf.int32))
            return out

        ds = self._trajectories(source, full=False, counter=self.skips)
        ds = ds.map(to_frames, num_parallel_calls=cfg.num_threads, deterministic=True)
        if not self.train:
            return ds.unbatch()
        ds = self._fail_if_never_any_frame(ds, source)
        return ds.interleave(
            tf.data.Dataset.from_tensor_slices, cycle_length=cfg.episode_buffer, block_length=1
        )

    def _fail_if_never_any_frame(self, ds: tf.data.Dataset, source: _Source) -> tf.data.Dataset:
        """Per-episode frame records of a repeated source, failing (with the source and host named) after more
        consecutive episodes without a frame than two passes over the whole split hold: this host's share has
        no frame at all, and the mixture would otherwise wait for one forever."""
        split = str(source.spec.split)
        limit = 2 * source.split_info.num_examples + 1
        message = (f"{rlds.BAD_EPISODE_TAG} dataset {source.spec.display_name!r}: host {self.process_index} of "
                   f"{self.process_count} has no training frame in its share of split {split!r}; use fewer hosts, "
                   "more episodes, or drop this source")

        def check(empty_run: tf.Tensor, frames: dict[str, tf.Tensor]):
            run = tf.where(tf.size(frames["frame_index"]) > 0, tf.constant(0, tf.int64), empty_run + 1)
            with tf.control_dependencies([tf.debugging.assert_less(run, tf.constant(limit, tf.int64),
                                                                   message=message)]):
                return tf.identity(run), frames

        return ds.scan(tf.constant(0, tf.int64), check)

    def _build(self) -> tf.data.Dataset:
        cfg = self.config
        sizes = [self.statistics[s.spec.group].frames_per_source[s.spec.display_name] for s in self._sources]
        probs = mixture.mixture_weights([s.spec.weight for s in self._sources], sizes if cfg.balance_by_size else None)
        self.mixture_probabilities = probs
        host = self.process_index  # every host draws its own mixing, shuffling and augmentation
        ds = mixture.mix([self._frames(s) for s in self._sources], probs, seed=_seed(cfg.seed, "mix", host),
                         train=self.train)
        if self.train:
            ds = ds.shuffle(cfg.shuffle_buffer, seed=_seed(cfg.seed, "shuffle", host), reshuffle_each_iteration=True)
        aug_seed = tf.constant(_seed(cfg.seed, "augment", host), tf.int64)
        ds = ds.enumerate().map(
            lambda i, f: frames.frame_transform(f, tf.stack([aug_seed, i]), cfg.frames, self.train),
            num_parallel_calls=cfg.num_threads, deterministic=True,
        )
        ds = ds.batch(cfg.batch_size, drop_remainder=self.train).prefetch(2)
        return ds.with_options(self._options())

    def _options(self) -> tf.data.Options:
        """The options of every dataset this pipeline iterates (the stream and the statistics pass)."""
        cfg = self.config
        options = tfdata.options(threads=cfg.num_threads, autotune=cfg.autotune, ram_budget_gb=cfg.ram_budget_gb)
        options.experimental_external_state_policy = tf.data.experimental.ExternalStatePolicy.IGNORE  # skip counters
        return options

    # --- iteration ---------------------------------------------------------------------------------

    def _guarded(self, it: Iterator) -> Iterator:
        """Re-raises tf.data failures as errors that name the dataset, episode/file and field."""
        while True:
            try:
                yield next(it)
            except StopIteration:
                return
            except tf.errors.InvalidArgumentError as e:
                msg = e.message
                if rlds.BAD_EPISODE_TAG in msg:
                    detail = msg[msg.index(rlds.BAD_EPISODE_TAG) + len(rlds.BAD_EPISODE_TAG) :].split("\n")[0]
                    raise rlds.BadEpisodeError(detail.strip(" ]").replace("\\'", "'")) from None
                located = self._locate_undecodable_image(msg) if _IMAGE_DECODE_ERROR.search(msg) else None
                if located:
                    raise rlds.BadEpisodeError(located) from None
                raise
            except tf.errors.DataLossError as e:
                raise rlds.CorruptRecordError(self._locate_corruption(e)) from None

    def _locate_undecodable_image(self, message: str) -> str | None:
        """Re-reads the sources (encoded, in order) for the first observed image that does not decode; the
        stream decodes after the mix and shuffle, where the episode is no longer known. None if none is found."""
        reason = re.sub(r"\{\{.*?\}\}", "", message.split("\n")[0]).split(": ")[-1].strip()
        seen = set()
        for s in self._sources:
            where = (s.spec.data_dir, s.spec.name, str(s.spec.split))
            if where in seen:  # e.g. one source per atomic command over the same episodes
                continue
            seen.add(where)
            ds = self._trajectories(s, full=True, counter=rlds.SkipCounter(self.dataset_names))
            ds = ds.map(lambda _, traj: {k: traj[k] for k in ("episode_id", "image", "observed")})
            desc = f"locating the undecodable image in {s.spec.display_name}"
            total = s.split_info.num_examples
            for traj in tqdm(self._guarded(iter(ds)), desc=desc, total=total, unit="ep", leave=False):
                for step, (image, observed) in enumerate(zip(traj["image"].numpy(), traj["observed"].numpy(),
                                                             strict=True)):
                    if not observed:
                        continue
                    try:
                        tf.io.decode_image(image, channels=3, expand_animations=False)
                    except tf.errors.InvalidArgumentError:
                        episode = traj["episode_id"].numpy().decode()
                        return (f"dataset {s.spec.display_name!r}, episode {episode!r}, field image: step {step} "
                                f"does not decode ({reason})")
        return None

    def _locate_corruption(self, error: tf.errors.DataLossError) -> str:
        for s in self._sources:
            for path in s.split_info.filepaths:
                n = 0
                try:
                    for _ in tf.data.TFRecordDataset(str(path)):
                        n += 1
                except tf.errors.DataLossError:
                    return (f"dataset {s.spec.display_name!r}: corrupted record in file {path} after record {n} "
                            f"({error.message.splitlines()[0]})")
        return f"corrupted record: {error.message.splitlines()[0]}"

    def __iter__(self) -> DataPipeline:
        return self

    def __next__(self) -> batches.VLABatch | dict[str, np.ndarray]:
        batch = next(self._guarded(self._iterator))
        return self.to_model_batch({k: v.numpy() for k, v in batch.items()})

    def to_model_batch(self, frame_batch: Mapping[str, np.ndarray]) -> batches.VLABatch | dict[str, np.ndarray]:
        """A numpy frame batch (`tf_dataset` element) -> with a tokenizer, the VLABatch of cast_jax.data.batches;
        without one, the frame dict (image, image_mask, instruction, actions, action_mask, dataset_id, branch_id)
        that a model family turns into its own batch. `metadata` adds episode_id and frame_index."""
        window = self.config.trajectory.window
        image = frame_batch["image"]
        image_mask = frame_batch["image_mask"]
        if window == 1:
            image, image_mask = image[:, 0], None
        if self._encoder is None:
            out = {"image": image, "instruction": frame_batch["instruction"], "actions": frame_batch["actions"],
                   "action_mask": frame_batch["action_mask"], "dataset_id": frame_batch["dataset_id"],
                   "branch_id": frame_batch["branch_id"]}
            if image_mask is not None:
                out["image_mask"] = image_mask
            if self.metadata:
                out["episode_id"] = frame_batch["episode_id"]
                out["frame_index"] = frame_batch["frame_index"]
            return out
        batch = batches.make_model_inputs(
            image, list(frame_batch["instruction"]), frame_batch["actions"], encoder=self._encoder,
            action_mask=frame_batch["action_mask"], image_mask=image_mask,
            dataset_id=frame_batch["dataset_id"], branch_id=frame_batch["branch_id"],
        )
        return batch.with_metadata(frame_batch["episode_id"], frame_batch["frame_index"]) if self.metadata else batch

    # --- resume ------------------------------------------------------------------------------------

    def save_state(self, path: str) -> str:
        """Writes the stream position (tf.data iterator incl. shuffle buffer); returns the checkpoint path."""
        return tf.train.Checkpoint(iterator=self._iterator).write(path)

    def restore_state(self, path: str) -> None:
        """Continues the stream from `save_state`'s checkpoint (same config, host and statistics)."""
        tf.train.Checkpoint(iterator=self._iterator).read(path).assert_consumed()


def _has_instruction(traj: dict[str, tf.Tensor], source_index: int, counter: rlds.SkipCounter) -> tf.Tensor:
    ok = tf.reduce_any(tf.strings.length(tf.strings.strip(traj["instructions"])) > 0)

    def skip():
        with tf.control_dependencies([counter.add_no_instruction(source_index)]):
            return tf.constant(False)

    return tf.cond(ok, lambda: tf.constant(True), skip)


__all__ = ["DataPipeline", "Normalization"]
