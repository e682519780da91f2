"""A cast_jax dataset read one episode at a time for export.

Three layouts are cast_jax datasets (`open_source` tells them apart by their features; `Layout` describes each):

  * navigation: the CAST branch schema (`cast_jax.data.schema`: GNM builds, the synthetic world, augmentation
    outputs), whose actions are pose deltas;
  * manipulation: the CAST schema 1.1.0 with per-step actions (`steps/action` [D]: manipulation hindsight,
    `manipulation_counterfactual` and atomic branches, read for training by the `cast_manip` standardizer);
  * bridge: the Open X-Embodiment Bridge layout (`cast_jax.data.rlds.bridge_features`: the tabletop world's
    demonstrations, read for training by the `bridge` standardizer).

An exported episode keeps only the observed frames as steps (a step of RLDS or LeRobot is an observation);
nothing else is lost, the poses (and actions) after the last frame travel with it. N observed steps, F later
poses::

    images           N bytes      encoded frames, as stored (JPEG/PNG; never re-encoded); Bridge: the primary
                                  camera, image_0 (the one the `bridge` standardizer trains on)
    actions          [N, D] f32   navigation (D = 2): robot-frame delta from pose t to pose t+1 in waypoint-spacing
                                  units, the first step of the training target
                                  (`cast_jax.data.trajectory.navigation_targets`), 0 where there is no next pose (the
                                  last frame of an episode without a tail); manipulation and Bridge: the stored
                                  per-step action (e.g. 7-D: 6 end-effector deltas + gripper), unchanged
    states           [N, S] f32   CAST schema (S = 3): world-frame (x, y, yaw), metres and radians (manipulation:
                                  the end effector's); Bridge: the stored observation/state
    instructions     N str        step t's instruction. CAST schema: the episode's non-blank labels in turn,
                                  labels[t % K] ("" if K = 0), so every label is used and every step has one (the
                                  input pipeline draws one of the same candidates per frame); all K stay in
                                  metadata["instructions"]. Bridge: the stored per-step language_instruction
    rewards, discounts, terminals [N]  CAST schema: 0, 1, False (a cut or branched ending is not a terminal
                                  state); Bridge: as stored
    metadata         dict         the source's `episode_metadata` fields, unchanged
    future_positions [F, 2] f32, future_yaws [F] f32 (CAST schema), future_actions [F, D] f32 (manipulation): the
                                  unobserved steps after the last one (a counterfactual's atomic-policy poses, a
                                  window's tail), so chunks past the last step can be rebuilt
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator
from typing import Any

import numpy as np

from cast_jax.errors import InputError


class NotACastDatasetError(InputError, ValueError):
    """--src is a TFDS dataset, but not of the CAST schema."""


class UnexportableError(InputError, ValueError):
    """The source holds what the target format cannot represent (frames of several sizes, no episodes at all)."""


@dataclasses.dataclass(frozen=True)
class Layout:
    """Which kind of cast_jax dataset a source is, and the shapes and names of its exported fields.

    Attributes:
      kind: "navigation", "manipulation" or "bridge" (module docstring).
      action_dim, state_dim: D and S.
      action_names, state_names: the dimensions' names (LeRobot's feature names), None where unknown.
      metadata: the source's `episode_metadata` features (a tfds FeaturesDict), or None (the CAST schema's).
      camera: Bridge: the observation key of the exported frames.
    """

    kind: str
    action_dim: int
    state_dim: int
    action_names: tuple[str, ...] | None
    state_names: tuple[str, ...] | None
    metadata: Any = None
    camera: str = "image"

    @property
    def cast_schema(self) -> bool:
        return self.kind in ("navigation", "manipulation")

    def metadata_features(self) -> dict[str, Any]:
        """The exported episode_metadata features: the source's fields plus, in the CAST schema, the later steps'
        (future_position [F, 2], future_yaw [F] and, manipulation, future_action [F, D])."""
        import tensorflow_datasets as tfds

        from cast_jax.data import schema

        if not self.cast_schema:
            return dict(self.metadata.items()) if self.metadata is not None else {}
        future = {"future_position": tfds.features.Tensor(shape=(None, 2), dtype=np.float32),
                  "future_yaw": tfds.features.Tensor(shape=(None,), dtype=np.float32)}
        if self.kind == "manipulation":
            future["future_action"] = tfds.features.Tensor(shape=(None, self.action_dim), dtype=np.float32)
        return {**dict(schema.episode_features()["episode_metadata"].items()), **future}


NAVIGATION = Layout("navigation", 2, 3, ("forward", "left"), ("x", "y", "yaw"))
# Bridge's 7-D actions and states (cast_jax.tabletop.dataset's documentation of its layout).
BRIDGE_ACTION_NAMES = ("dx", "dy", "dz", "droll", "dpitch", "dyaw", "gripper")
BRIDGE_STATE_NAMES = ("x", "y", "z", "roll", "pitch", "yaw", "gripper")


def manipulation_layout(action_dim: int) -> Layout:
    names = BRIDGE_ACTION_NAMES if action_dim == len(BRIDGE_ACTION_NAMES) else None
    return Layout("manipulation", action_dim, 3, names, ("x", "y", "yaw"))


def bridge_layout(action_dim: int, state_dim: int, metadata: Any, camera: str) -> Layout:
    return Layout("bridge", action_dim, state_dim,
                  BRIDGE_ACTION_NAMES if action_dim == len(BRIDGE_ACTION_NAMES) else None,
                  BRIDGE_STATE_NAMES if state_dim == len(BRIDGE_STATE_NAMES) else None, metadata, camera)


@dataclasses.dataclass(frozen=True, eq=False)
class ExportEpisode:
    """One episode as the exporters write it (module docstring for the fields and their shapes; rewards,
    discounts and terminals default to 0, 1 and False, future_actions to none)."""

    images: list[bytes]
    actions: np.ndarray
    states: np.ndarray
    instructions: list[str]
    metadata: dict[str, Any]
    future_positions: np.ndarray
    future_yaws: np.ndarray
    future_actions: np.ndarray | None = None
    rewards: np.ndarray | None = None
    discounts: np.ndarray | None = None
    terminals: np.ndarray | None = None

    def __post_init__(self):
        n = len(self.images)
        for field, default, dtype in (("rewards", 0, np.float32), ("discounts", 1, np.float32),
                                      ("terminals", False, np.bool_)):
            value = getattr(self, field)
            object.__setattr__(self, field, np.full(n, default, dtype) if value is None else np.asarray(value, dtype))

    def __len__(self) -> int:
        return len(self.images)

    @property
    def name(self) -> str:
        """How error messages name the episode: its id (the CAST schema's, Bridge's number) or file path."""
        meta = self.metadata
        return repr(meta.get("episode_id", meta.get("file_path", "?")))


def step_instructions(labels: list[str], num_steps: int) -> list[str]:
    """An episode's labels -> one per step, the K non-blank ones in turn (blank ones are no instruction, as in
    `cast_jax.data.trajectory.sample_instructions`); "" everywhere when K = 0."""
    candidates = [label for label in labels if label.strip()]
    return [candidates[t % len(candidates)] if candidates else "" for t in range(num_steps)]


def _feature_paths(features: Any, prefix: str = "") -> set[str]:
    """Every leaf of a tfds FeaturesDict as "steps/observation/image"-style paths."""
    import tensorflow_datasets as tfds

    if isinstance(features, tfds.features.Dataset):
        return _feature_paths(features.feature, prefix)
    if isinstance(features, tfds.features.FeaturesDict):
        return set().union(*(_feature_paths(v, f"{prefix}{k}/") for k, v in features.items()))
    return {prefix.rstrip("/")}


def _bridge_camera(paths: set[str]) -> str | None:
    """The primary camera of a Bridge-layout source (image_0, else image), None when it has neither."""
    return next((c for c in ("image_0", "image") if f"steps/observation/{c}" in paths), None)


def source_layout(features: Any) -> Layout:
    """The `Layout` of a source with these tfds features; NotACastDatasetError naming what it lacks of each."""
    import tensorflow_datasets as tfds

    from cast_jax.data import schema

    paths = _feature_paths(features)
    missing_cast = sorted(_feature_paths(schema.episode_features()) - paths)
    if not missing_cast:
        if "steps/action" not in paths:
            return NAVIGATION
        shape = features["steps"].feature["action"].shape
        if len(shape) != 1 or shape[0] is None:
            raise NotACastDatasetError(f"its steps/action has shape {shape}; the CAST schema's is [D]")
        return manipulation_layout(int(shape[0]))
    camera = _bridge_camera(paths)
    bridge = {"steps/action", "steps/observation/state", "steps/language_instruction"}
    missing_bridge = sorted(bridge - paths) + ([] if camera else ["steps/observation/image_0"])
    if not missing_bridge:
        step = features["steps"].feature
        action, state, image = step["action"].shape, step["observation"]["state"].shape, step["observation"][camera]
        if len(action) == 1 and len(state) == 1 and isinstance(image, tfds.features.Image):
            metadata = dict(features.items()).get("episode_metadata")
            return bridge_layout(int(action[0]), int(state[0]), metadata, camera)
        missing_bridge = [f"[D] steps/action and [S] steps/observation/state (has {action} and {state}) and an "
                          f"Image steps/observation/{camera}"]
    raise NotACastDatasetError(f"not a cast_jax dataset: neither the CAST branch schema (cast_jax/data/schema.py; it "
                               f"lacks {', '.join(missing_cast)}) nor the Bridge layout (cast_jax.data.rlds."
                               f"bridge_features; it lacks {', '.join(missing_bridge)})")


def open_source(src: str) -> tuple[Any, Layout]:
    """The tfds builder of the cast_jax dataset in `src` (the folder holding dataset_info.json) and its layout.

    FileNotFoundError when there is no dataset there (naming the built datasets below it, if any);
    NotACastDatasetError when it is another layout (naming the fields it lacks of each cast_jax layout).
    """
    import tensorflow as tf
    import tensorflow_datasets as tfds

    from cast_jax.data import rlds

    src = str(src).rstrip("/")
    if not tf.io.gfile.exists(f"{src}/dataset_info.json"):
        below = rlds.list_datasets(src) if tf.io.gfile.isdir(src) else []
        hint = f"; datasets below it: {', '.join(below)} (each in NAME[/CONFIG]/VERSION)" if below else ""
        raise FileNotFoundError(f"--src={src}: no dataset_info.json there; expected a built cast_jax dataset "
                                f"directory such as DATA_DIR/NAME/VERSION{hint}")
    builder = tfds.builder_from_directory(src)
    try:
        return builder, source_layout(builder.info.features)
    except NotACastDatasetError as e:
        raise NotACastDatasetError(f"--src={src}: {e}") from None


def num_episodes(builder: Any) -> int:
    return sum(split.num_examples for split in builder.info.splits.values())


def _flatten(episode: dict[str, Any], layout: Layout) -> dict[str, Any]:
    """One raw episode (tf) -> its steps stacked, with the per-step action of `layout`."""
    import tensorflow as tf

    from cast_jax.data.rlds import stack_steps
    from cast_jax.data.trajectory import navigation_targets

    episode = stack_steps(episode)
    steps, meta = episode["steps"], episode.get("episode_metadata", {})
    if not layout.cast_schema:
        n = tf.shape(steps["action"])[0]
        stored = lambda key, default, dtype: tf.cast(steps[key], dtype) if key in steps else tf.fill([n], default)
        return {"image": steps["observation"][layout.camera], "observed": tf.ones([n], tf.bool),
                "state": steps["observation"]["state"], "action": steps["action"],
                "instruction": steps["language_instruction"], "reward": stored("reward", 0.0, tf.float32),
                "discount": stored("discount", 1.0, tf.float32), "terminal": stored("is_terminal", False, tf.bool),
                **({"metadata": meta} if meta else {})}
    position, yaw = steps["observation"]["position"], steps["observation"]["yaw"]
    if layout.kind == "navigation":
        action, _ = navigation_targets(position, yaw, meta["waypoint_spacing"], 1)
        action = action[:, 0]
    else:
        action = steps["action"]
    return {"image": steps["observation"]["image"], "observed": steps["is_observed"], "position": position,
            "yaw": yaw, "action": action, "metadata": meta}


def _decode(value: Any) -> Any:
    if isinstance(value, bytes):
        return value.decode("utf-8")
    if isinstance(value, np.ndarray) and value.dtype == object:
        return [_decode(v) for v in value]
    return value.item() if isinstance(value, np.generic) else value


def export_episode(flat: dict[str, Any], layout: Layout = NAVIGATION) -> ExportEpisode:
    """The numpy form of `_flatten`'s output -> the exported episode (observed prefix as steps)."""
    n = int(np.count_nonzero(flat["observed"]))  # both layouts observe a prefix
    metadata = {k: _decode(v) for k, v in flat.get("metadata", {}).items()}
    actions = np.asarray(flat["action"], np.float32).reshape(len(flat["observed"]), -1)
    if not layout.cast_schema:
        return ExportEpisode(
            images=list(flat["image"]), actions=actions, states=np.asarray(flat["state"], np.float32),
            instructions=[_decode(x) for x in flat["instruction"]], metadata=metadata,
            future_positions=np.zeros((0, 2), np.float32), future_yaws=np.zeros(0, np.float32),
            rewards=flat["reward"], discounts=flat["discount"], terminals=flat["terminal"])
    states = np.concatenate([flat["position"], flat["yaw"].reshape(-1, 1)], -1).astype(np.float32)
    return ExportEpisode(
        images=list(flat["image"][:n]),
        actions=actions[:n],
        states=states[:n],
        instructions=step_instructions(metadata["instructions"], n),
        metadata=metadata,
        future_positions=np.asarray(flat["position"][n:], np.float32).reshape(-1, 2),
        future_yaws=np.asarray(flat["yaw"][n:], np.float32).reshape(-1),
        future_actions=actions[n:] if layout.kind == "manipulation" else None,
    )


def read_split(builder: Any, split: str, layout: Layout = NAVIGATION) -> Iterator[ExportEpisode]:
    """The episodes of `split` in their stored order, one at a time (memory: a few episodes); image features
    stay encoded (the stored bytes)."""
    import tensorflow_datasets as tfds

    from cast_jax.data.rlds import _skip_image_decoding
    from cast_jax.data.tfdata import untuned

    ds = builder.as_dataset(split=split, shuffle_files=False, read_config=tfds.ReadConfig(try_autocache=False),
                            decoders=_skip_image_decoding(builder.info.features))
    flat = ds.map(lambda episode: _flatten(episode, layout), num_parallel_calls=2, deterministic=True)
    for episode in untuned(flat.prefetch(2)).as_numpy_iterator():
        yield export_episode(episode, layout)
