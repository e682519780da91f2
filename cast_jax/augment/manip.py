"""CAST for manipulation (``--config=augment:manip``): Bridge-layout episodes with task and subtask labels ->
a CAST RLDS dataset with per-step actions (original, counterfactual and atomic episodes).

The paper changes two things for manipulation, and so does this module; everything else is the navigation
pipeline's (the output-folder manifest and resumption, the row logs, the VLM layer with its answer store,
`stages._ask`, the per-row seeds, the train/val split and the dataset writer):

  ingest          every episode of `source_splits` of ``<src>/tfds/<source_name>`` with its per-step labels
                  (``<src>/embodied_features.json``, `cast_jax.data.subtasks`); the task instruction is the
                  original (hindsight) label, no describe/summarize/filter;
  decompose       the subtask segments (their starts are the decision points);
  counterfactual  the manipulation prompt (`prompts.manip_counterfactual_request`) at every decision point:
                  other tasks, each paired with the subtask it starts with, from the subtasks offered there
                  (with the tabletop's ``<src>/scenes.json``: those of the scene's items,
                  `tabletop.labels.offered_subtasks`; otherwise every subtask label of the dataset);
  actions         the manipulation atomic policy's action (non-chunked, 7-D) for each proposed subtask at the
                  decision point, from the frames seen up to it (seeded per row);
  write           per episode: the original episode with its task, a `schema.manipulation_counterfactual`
                  per kept action (the `counterfactual_prefix` frames before the branch, then the branch
                  frame with the atomic policy's action), and the atomic episodes of its subtask segments; all
                  in the original's source split with `keep_source_split` (configs/augment.py manip).

The dataset reads with ``config.data.standardize=cast_manip`` (configs/manip.py).
"""

from __future__ import annotations

import collections
import io
import json
import time
from pathlib import Path
from typing import Any

import ml_collections
import numpy as np
from PIL import Image

from cast_jax.augment import backends, pipeline, prompts
from cast_jax.augment.rows import RowLog
from cast_jax.augment.stages import Context, _ask, derived_seed
from cast_jax.augment.vlm import AnswerStore, CachedBackend, label_correctness
from cast_jax.augment.vlm.base import MANIP_STAGES
from cast_jax.augment.vlm.pricing import CostGuard
from cast_jax.augment.write import TFDS_DIR, write_dataset
from cast_jax.data import schema
from cast_jax.data.config import DataSource
from cast_jax.data.subtasks import LabeledEpisode, SubtaskLabelError, atomic_episodes, labeled_episodes, segments
from cast_jax.errors import ConfigError, InputError
from cast_jax.policies import AtomicPolicy
from cast_jax.tabletop import goals, labels
from cast_jax.tabletop.scene import Scene, scene_from_dict

STAGES: tuple[str, ...] = ("ingest", "decompose", "counterfactual", "actions")
ACTION_DIM = 7
LABELS_FILE = "embodied_features.json"
SCENES_FILE = "scenes.json"


class NoEpisodesError(InputError, FileNotFoundError):
    """A source without a readable Bridge-layout dataset or label file."""


def splits(config: ml_collections.ConfigDict) -> list[str]:
    return [s.strip() for s in config.source_splits.split(",") if s.strip()]


def check(config: ml_collections.ConfigDict) -> None:
    """ConfigError naming the first manipulation field that cannot work."""
    if not splits(config):
        raise ConfigError(f"--config.source_splits={config.source_splits!r}: name at least one split")
    if config.counterfactual_actions != "atomic_policy":
        raise ConfigError(f"--config.counterfactual_actions={config.counterfactual_actions!r}: manipulation draws "
                          "its counterfactual actions from the atomic policy (atomic_policy)")
    if config.counterfactual_prefix < 0:
        raise ConfigError(f"--config.counterfactual_prefix={config.counterfactual_prefix}: expected >= 0 frames")
    if config.mirror_episodes:
        raise ConfigError("--config.mirror_episodes=True: navigation only (a manipulation action has no mirror "
                          "image without its arm's frames)")


def labels_path(config: ml_collections.ConfigDict) -> str:
    return config.labels or str(Path(config.src) / LABELS_FILE)


def read_episodes(config: ml_collections.ConfigDict, src: Path) -> tuple[dict[str, LabeledEpisode], dict[str, str]]:
    """{file path: labeled episode} of every source split, in record order, and {file path: its split}."""
    data_dir = src / TFDS_DIR
    if not (data_dir / config.source_name).is_dir() or not Path(labels_path(config)).is_file():
        raise NoEpisodesError(f"--config.src={src}: expected {TFDS_DIR}/{config.source_name}/ (a Bridge-layout "
                              f"dataset) and {labels_path(config)} (its subtask labels), as python -m "
                              "cast_jax.tabletop.dataset writes them")
    out: dict[str, LabeledEpisode] = {}
    split_of: dict[str, str] = {}
    for split in splits(config):
        source = DataSource(name=config.source_name, data_dir=str(data_dir), split=split, standardize="bridge")
        for episode in labeled_episodes(source, labels_path(config)):
            if episode.file_path in out:
                raise SubtaskLabelError(f"episode {episode.file_path!r} appears twice in {config.source_name}")
            out[episode.file_path] = episode
            split_of[episode.file_path] = split
    return out, split_of


def val_episodes(config: ml_collections.ConfigDict, split_of: dict[str, str]) -> set[str] | None:
    """With `keep_source_split`, the episodes read from any split but "train" (each keeps its split, so an arm
    trained on the originals alone holds out the same ones); else None (the `val_fraction` re-split)."""
    return {k for k, split in split_of.items() if split != "train"} if config.keep_source_split else None


class _Offers:
    """The subtasks offered at a decision point: the scene's (tabletop scenes.json), else the dataset's."""

    def __init__(self, src: Path, episodes: dict[str, LabeledEpisode]) -> None:
        path = src / SCENES_FILE
        entries = json.loads(path.read_text()) if path.is_file() else {}
        self.scenes: dict[str, tuple[Scene, goals.Goal]] = {
            k: (scene_from_dict(v["scene"]), goals.Goal(v["goal"]["object"], v["goal"]["vessel"]))
            for k, v in entries.items()}
        self.vocabulary = sorted({s for e in episodes.values() for s in e.subtasks})

    def __call__(self, episode: str, executed: str) -> list[str]:
        if episode not in self.scenes:
            return self.vocabulary
        scene, goal = self.scenes[episode]
        return labels.offered_subtasks(scene, labels.held_at(scene, goal, executed),
                                       labels.lowered_at(scene, goal, executed))


def _frame(data: bytes, size: tuple[int, int]) -> np.ndarray:
    with Image.open(io.BytesIO(data)) as img:
        img = img.convert("RGB")
        if img.size != (size[1], size[0]):
            img = img.resize((size[1], size[0]), Image.Resampling.BILINEAR)
        return np.asarray(img, np.uint8)


def policy_action(policy: AtomicPolicy, episode: LabeledEpisode, frame: int, command: str, seed: int) -> np.ndarray:
    """The atomic policy's action (7,) for `command` at `frame`, from the frames up to it (masked before 0)."""
    context, size = policy.config.context, tuple(policy.config.input_size)
    idx = np.arange(frame - context + 1, frame + 1)
    images = np.stack([_frame(episode.images[max(int(i), 0)], size) for i in idx])
    return policy.sample(images[None], [command], seed, (idx >= 0)[None])[0, 0]


# -- stages -------------------------------------------------------------------------------------


def ingest(ctx: Context, episodes: dict[str, LabeledEpisode]) -> None:
    log = ctx.logs["ingest"]
    for key, episode in episodes.items():
        ctx.trajectories[key] = episode
        if key not in log:
            log.append([{"key": key, "status": "ok", "reason": "", "frames": len(episode)}])


def decompose(ctx: Context) -> None:
    log = ctx.logs["decompose"]
    for key, episode in ctx.trajectories.items():
        if key not in log:
            log.append([{"key": key, "segments": [list(s) for s in segments(episode.subtasks)]}])
        ctx.segments[key] = [tuple(s) for s in log.get(key)["segments"]]


def counterfactual(ctx: Context, offers: _Offers) -> None:
    log, pending = ctx.logs["counterfactual"], []
    for key, episode in ctx.trajectories.items():
        done: list[str] = []
        for start, _, executed in ctx.segments[key]:
            row_key = f"{key}:{start}"
            offered = [s for s in offers(key, executed) if s != executed]
            if row_key not in log and offered:
                request = prompts.manip_counterfactual_request(
                    episode.images[start], [episode.instruction], list(dict.fromkeys(done)), executed, offered,
                    {"episode": key, "frame": start})
                pending.append((row_key, request, {"episode": key, "frame": start, "executed": executed}))
            done.append(executed)

    def finish(row: dict[str, Any], response: Any) -> dict[str, Any]:
        truth = label_correctness(response, "counterfactuals")
        items = [{"index": p.index, "task": p.task, "subtask": p.subtask,
                  "correct": None if truth is None else truth[p.index]}
                 for p in prompts.parse_manip_counterfactual(response.answer)]
        return {**row, "items": items}

    _ask(ctx, "counterfactual", pending, finish)


def draw_actions(ctx: Context) -> None:
    """`ctx.actions` (the atomic policy) for every proposed subtask, each row seeded by its key."""
    log = ctx.logs["actions"]
    todo = [(f"{row['key']}:{item['index']}", row, item) for row in ctx.logs["counterfactual"].rows()
            if row["episode"] in ctx.trajectories for item in row["items"]]
    for key, row, item in ctx.progress([t for t in todo if t[0] not in log], "actions"):
        action = ctx.actions(ctx.trajectories[row["episode"]], row["frame"], item["subtask"],
                             derived_seed(ctx.config.seed, "action", key))
        finite = bool(np.isfinite(action).all())
        log.append([{"key": key, "episode": row["episode"], "frame": row["frame"], "index": item["index"],
                     "task": item["task"], "subtask": item["subtask"], "correct": item["correct"],
                     "action": action.astype(float).tolist() if finite else None,
                     "status": "kept" if finite else "rejected", "reason": "" if finite else "not_finite"}])


def episodes(ctx: Context) -> dict[str, list[schema.Episode]]:
    """{episode: its original, counterfactual and atomic episodes}, in row order."""
    name = ctx.config.name
    sources = {key: episode.episode(name) for key, episode in ctx.trajectories.items()}
    out = {key: [source] for key, source in sources.items()}
    for row in ctx.logs["actions"].rows():
        if row["status"] == "kept" and row["episode"] in sources:
            source, b = sources[row["episode"]], row["frame"]
            out[row["episode"]].append(schema.manipulation_counterfactual(
                source, start=max(0, b - ctx.config.counterfactual_prefix), branch_frame=b,
                action=np.asarray(row["action"], np.float32), instruction=row["task"],
                atomic_command=row["subtask"], counterfactual_index=row["index"],
                episode_id=f"{source.episode_id}/cf{b}-{row['index']}"))
    for key, episode in ctx.trajectories.items():
        out[key] += atomic_episodes(episode, name, ("subtask",))
    return out


def write(ctx: Context, val: set[str] | None = None) -> dict[str, int]:
    """The dataset ``<out>/tfds/<name>/1.0.0`` unless it is already there (val: `val_episodes`); its episode
    counts."""
    return write_dataset(ctx, lambda: episodes(ctx), val=val, action_dim=ACTION_DIM,
                         description="CAST manipulation augmentation (cast_jax.augment): original, counterfactual "
                                     "and atomic episodes with per-step actions.")


def _accuracy(flags: list[bool | None]) -> dict[str, Any] | None:
    if not flags or any(f is None for f in flags):
        return None
    return {"labels": len(flags), "correct": sum(flags), "accuracy": round(sum(flags) / len(flags), 4)}


def report(ctx: Context, counts: dict[str, int]) -> dict[str, Any]:
    """``<out>/report.json`` and ``report.md``: per stage counts, episodes, subtask histograms, accuracy."""
    cf = list(ctx.logs["counterfactual"].rows())
    acts = list(ctx.logs["actions"].rows())
    kept = [r for r in acts if r["status"] == "kept"]
    original = collections.Counter(s[2] for segs in ctx.segments.values() for s in segs)
    out = {
        "stages": {
            "ingest": {"in": len(ctx.logs["ingest"]), "kept": len(ctx.trajectories)},
            "decompose": {"episodes": len(ctx.segments), "segments": sum(original.values())},
            "counterfactual": {"decision_points": len(cf), "tasks": sum(len(r["items"]) for r in cf),
                               "decision_points_without_tasks": sum(not r["items"] for r in cf)},
            "actions": {"in": len(acts), "kept": len(kept),
                        "rejected": dict(collections.Counter(r["reason"] for r in acts if r["status"] != "kept"))},
        },
        "episodes": counts,
        "histograms": {"original_subtasks": dict(original.most_common()),
                       "counterfactual_subtasks": dict(collections.Counter(r["subtask"] for r in kept).most_common())},
        "label_accuracy": {"counterfactual_tasks": _accuracy([r["correct"] for r in kept])},
        "vlm_usage": ctx.vlm.usage(MANIP_STAGES),
    }
    lines = ["# CAST manipulation augmentation report", "", "## Stages", ""]
    lines += [f"- **{stage}**: " + ", ".join(f"{k} {v}" for k, v in c.items()) for stage, c in out["stages"].items()]
    lines += ["", "## Episodes", ""] + [f"- {k}: {v}" for k, v in counts.items()]
    for name, hist in out["histograms"].items():
        lines += ["", f"## {name.replace('_', ' ')}", "", "| subtask | episodes |", "|---|---|"]
        lines += [f"| {k} | {v} |" for k, v in hist.items()]
    acc = out["label_accuracy"]["counterfactual_tasks"]
    lines += ["", "## Label accuracy", "", "- counterfactual tasks: " + (
        "not recorded by the backend" if acc is None else f"{acc['correct']}/{acc['labels']} = {acc['accuracy']:.1%}")]
    for name, text in (("report.json", json.dumps(out, indent=2) + "\n"), ("report.md", "\n".join(lines) + "\n")):
        tmp = (ctx.out / name).with_suffix(".tmp")
        tmp.write_text(text)
        tmp.replace(ctx.out / name)
    return out


def run(config: ml_collections.ConfigDict, origin: dict[str, str] | None = None) -> dict[str, Any]:
    """Runs (or resumes) the manipulation stages; returns what `pipeline.run` returns."""
    pipeline.check_config(config)
    check(config)
    src, out = Path(config.src).resolve(), Path(config.out).resolve()
    found, split_of = read_episodes(config, src)
    expected = pipeline.manifest(config, src, [(k, src) for k in found], origin)
    pipeline.check_output(out, expected)
    policy = AtomicPolicy.load(config.atomic_policy)  # RunNotFoundError: a missing or non-atomic run
    if policy.config.horizon != 1 or policy.config.action_dim != ACTION_DIM:
        raise ConfigError(f"--config.atomic_policy={config.atomic_policy}: not a manipulation atomic policy "
                          f"(horizon {policy.config.horizon}, {policy.config.action_dim}-D actions); train one with "
                          "--config=atomic:manip")
    out.mkdir(parents=True, exist_ok=True)
    pipeline.write_json(out / pipeline.MANIFEST, expected)
    logs = {stage: RowLog(out / pipeline.ROWS_DIR / f"{stage}.jsonl") for stage in STAGES}
    guard = CostGuard(config.vlm.max_cost_usd)
    vlm_backend = backends.make(config, src, out / pipeline.ANSWERS_DIR, guard)
    seconds: dict[str, float] = {}
    with AnswerStore(out / pipeline.ANSWERS_DIR, vlm_backend.name) as store:
        vlm = CachedBackend(vlm_backend, store, batch_size=config.vlm.batch_size)
        if config.vlm.max_cost_usd > 0:
            guard.spent = vlm.usage(MANIP_STAGES)["cost_usd"] or 0.0
        ctx = Context(config, out, vlm, lambda e, b, command, seed: policy_action(policy, e, b, command, seed), logs)
        offers = _Offers(src, found)
        for name, stage in (("ingest", lambda c: ingest(c, found)), ("decompose", decompose),
                            ("counterfactual", lambda c: counterfactual(c, offers)),
                            ("actions", draw_actions)):
            failed, start = vlm.failed, time.perf_counter()
            stage(ctx)
            seconds[name] = time.perf_counter() - start
            if vlm.failed > failed:
                raise pipeline.unanswered(store, name, vlm.failed - failed)
        start = time.perf_counter()
        counts = write(ctx, val_episodes(config, split_of))
        seconds["write"], start = time.perf_counter() - start, time.perf_counter()
        summary = report(ctx, counts)
        seconds["report"] = time.perf_counter() - start
    summary["vlm"] = {"calls": vlm.calls, "requests_sent": vlm.requests_sent, "cache_hits": vlm.cache_hits}
    summary["rows_written"] = {stage: log.written for stage, log in logs.items()}
    summary["seconds"] = seconds
    return summary
