"""Configuration of the input pipeline: plain frozen dataclasses, serializable with `to_dict`."""

from __future__ import annotations

import dataclasses
import enum
from collections.abc import Callable
from typing import Any, Literal

from cast_jax.atomic_commands import ATOMIC_COMMANDS

OnBad = Literal["error", "skip"]


class Normalization(enum.StrEnum):
    """How raw action targets map to the model's range (one affine map per dimension).

    NONE: unchanged (navigation targets are already divided by the waypoint spacing).
    NORMAL: (x - mean) / std.
    BOUNDS: p01 -> -1, p99 -> +1 (values beyond are clipped by the action tokenizer; counted).
    MINMAX: min -> -1, max -> +1: nothing is clipped (diffusion policies, whose samples live in [-1, 1]
      and must reach the sharpest turn in the data).
    """

    NONE = "none"
    NORMAL = "normal"
    BOUNDS = "bounds"
    MINMAX = "minmax"


@dataclasses.dataclass(frozen=True)
class DataSource:
    """One component of the mixture: an RLDS dataset (or one branch of it) and its weight.

    Attributes:
      name: RLDS dataset under `data_dir`, optionally "name/config" and ":version" ("gnm/img224:1.0.0").
      data_dir: local path or gs:// URL.
      split: a TFDS split expression ("train", "val", "train[:90%]").
      standardize: a built-in standardizer name ("cast", "cast_manip", "bridge", "navbench"; see
        rlds.STANDARDIZERS) or a `cast_jax.data.rlds.Standardizer` for new data.
      branches: keep only episodes of these branches ("hindsight", "counterfactual", "atomic"; CAST
        schema standardizers only); empty keeps all.
      weight: sampling weight in the mixture (renormalized over sources).
      stats_group: sources with the same group share one set of statistics (default: `name`), e.g.
        the hindsight and counterfactual branches of one dataset.
      label: name used in metrics (`dataset_id` resolves to it); default `name` (+ "/branch").
      waypoint_spacing: override the episodes' metres per step (navigation standardizers).
      allow_short_episodes: train on episodes shorter than the horizon, with padded chunks (e.g. atomic
        segments); otherwise they are bad input (an error, or a counted skip).
      allow_empty_instruction: train episodes without any instruction on an empty prompt; otherwise they
        are dropped (counted, it is normal for partly labeled data).
      atomic_command: one of cast_jax.atomic_commands.ATOMIC_COMMANDS: keep only the frames that are
        training samples of this command (`cast_jax.augment.decompose.frame_labels`, from odometry) and
        make it their instruction; navigation sources only. One source per command gives label balance.
    """

    name: str
    data_dir: str
    split: str = "train"
    standardize: str | Any = "cast"
    branches: tuple[str, ...] = ()
    weight: float = 1.0
    stats_group: str | None = None
    label: str | None = None
    waypoint_spacing: float | None = None
    allow_short_episodes: bool = False
    allow_empty_instruction: bool = False
    atomic_command: str = ""

    def __post_init__(self):
        if self.atomic_command and self.atomic_command not in ATOMIC_COMMANDS:
            raise ValueError(f"dataset {self.name!r}: atomic_command {self.atomic_command!r} is not one of "
                             f"{list(ATOMIC_COMMANDS)}")

    @property
    def group(self) -> str:
        return self.stats_group or self.name

    @property
    def display_name(self) -> str:
        if self.label:
            return self.label
        return self.name + ("/" + "+".join(self.branches) if self.branches else "")


CHUNK_ENDS = ("mask", "hold")


@dataclasses.dataclass(frozen=True)
class TrajectoryConfig:
    """Per-episode transforms (run before frames are mixed and shuffled).

    Attributes:
      horizon: H, steps per action chunk.
      window: T, observations per sample (t-T+1..t); 1 = the current frame only.
      counterfactual_label_frames: how many frames before the branch frame b also carry the
        counterfactual label (their chunks run along the prefix into the counterfactual ending);
        None = the whole prefix (the paper's choice), 0 = only b.
      max_frames_per_episode: keep at most this many (seeded, uniformly chosen) frames of an episode, so
        long episodes do not dominate; None keeps all.
      require_full_chunk: drop frames whose chunk runs past the episode end instead of padding it.
      chunk_end: what a navigation chunk holds past the episode's last pose. "mask": nothing (the steps carry
        no target); "hold": the robot stays at its last pose (zero deltas that train like real steps, as
        GNM-style policies pad), so an episode's end teaches stopping there and no chunk is partial.
    """

    horizon: int = 8
    window: int = 1
    counterfactual_label_frames: int | None = None
    max_frames_per_episode: int | None = None
    require_full_chunk: bool = False
    chunk_end: str = "mask"

    def __post_init__(self):
        if self.horizon < 1 or self.window < 1:
            raise ValueError(f"horizon and window must be >= 1, got {self.horizon}, {self.window}")
        if self.chunk_end not in CHUNK_ENDS:
            raise ValueError(f"chunk_end must be one of {CHUNK_ENDS}, got {self.chunk_end!r}")
        frames = self.counterfactual_label_frames
        if frames is not None and frames < 0:
            raise ValueError(f"counterfactual_label_frames must be None or >= 0, got {frames}")


@dataclasses.dataclass(frozen=True)
class FrameConfig:
    """Per-frame transforms, after the shuffle (images are decoded only here).

    Attributes:
      image_size: (height, width) of the model's images.
      augment: random resized crop + colour jitter (training only), each op with its own seed.
      crop_scale: area fraction range of the random crop.
      crop_ratio: aspect ratio range of the random crop.
      brightness, contrast, saturation, hue: jitter magnitudes (0 disables an op).
      history_dropout: probability of masking each past frame of the window (never the current one).
    """

    image_size: tuple[int, int] = (224, 224)
    augment: bool = False
    crop_scale: tuple[float, float] = (0.8, 1.0)
    crop_ratio: tuple[float, float] = (0.9, 1.1)
    brightness: float = 0.1
    contrast: float = 0.1
    saturation: float = 0.1
    hue: float = 0.02
    history_dropout: float = 0.0


@dataclasses.dataclass(frozen=True)
class PipelineConfig:
    """The whole input pipeline.

    Attributes:
      sources: the mixture's components; `dataset_id` indexes this tuple.
      trajectory, frames: the two transform stages.
      batch_size: per-host batch size.
      normalization: how actions are normalized; `unnormalized_dims` are left raw (e.g. a gripper),
        added to the standardizer's own list.
      clip_actions: clip normalized actions to [-1, 1] in the batch's `actions` (tokens always clip).
      balance_by_size: multiply each source's weight by its number of training frames (counted by the
        statistics pass, before `max_frames_per_episode` subsampling).
      shuffle_buffer: frames held (still encoded) by the shuffle; with `episode_buffer` and the
        prefetch depth, this bounds RAM.
      episode_buffer: episodes interleaved when flattening to frames (decorrelates neighbours).
      num_threads: tf.data worker threads (parallel reads, transforms and decoding).
      autotune: let tf.data's autotuner resize buffers and parallelism as it runs (within `ram_budget_gb`).
        Off, the stages run with `num_threads` and their fixed buffer depths. Off by default: the stages'
        parallelism is set explicitly, and an autotuned iterator's destruction waits for its tuning thread
        (about 0.5 s), which piles up where a program makes and drops many pipelines (the experiment's arms
        and evaluations: collections of their garbage took 20-70 s each).
      ram_budget_gb: tf.data autotune's RAM budget (with `autotune`).
      seed: everything random (file order, shuffles, instruction choice, augmentation) derives from it.
      on_bad_episode: NaN/inf values, observed steps without an image, short episodes: raise, or skip
        and count (`DataPipeline.skip_counts`).
      statistics_dir: where statistics are cached (local or gs://).
    """

    sources: tuple[DataSource, ...]
    trajectory: TrajectoryConfig = TrajectoryConfig()
    frames: FrameConfig = FrameConfig()
    batch_size: int = 32
    normalization: Normalization = Normalization.BOUNDS
    unnormalized_dims: tuple[int, ...] = ()
    clip_actions: bool = False
    balance_by_size: bool = False
    shuffle_buffer: int = 10_000
    episode_buffer: int = 16
    num_threads: int = 8
    autotune: bool = False
    ram_budget_gb: float = 4.0
    seed: int = 0
    on_bad_episode: OnBad = "error"
    statistics_dir: str = "~/.cache/cast_jax/statistics"

    def __post_init__(self):
        if not self.sources:
            raise ValueError("a pipeline needs at least one source")
        if any(not s.weight > 0 for s in self.sources):
            raise ValueError(f"source weights must be > 0, got {[s.weight for s in self.sources]}")
        if self.on_bad_episode not in ("error", "skip"):
            raise ValueError(f"on_bad_episode must be 'error' or 'skip', got {self.on_bad_episode!r}")
        labels = [s.display_name for s in self.sources]
        if len(set(labels)) != len(labels):
            raise ValueError(f"source labels must be unique (set DataSource.label), got {labels}")


def to_dict(obj: Any) -> Any:
    """Dataclasses/enums/tuples -> JSON-able values (callables by qualified name)."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: to_dict(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, enum.Enum):
        return obj.value
    if isinstance(obj, list | tuple):
        return [to_dict(v) for v in obj]
    if isinstance(obj, dict):
        return {str(k): to_dict(v) for k, v in obj.items()}
    if isinstance(obj, Callable):
        return f"{getattr(obj, '__module__', '?')}.{getattr(obj, '__qualname__', repr(obj))}"
    return obj
