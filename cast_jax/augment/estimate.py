"""What a run would send and cost, without sending anything: ``python -m cast_jax.augment ... --dry_run``.

Later stages ask about earlier answers, so their counts come from what needs no VLM: describe is exact (one
request per described frame); summarize is exact (the seeded windows); filter is an upper bound (windows
with atomic segments; a window whose summary has no instruction is dropped without asking); counterfactual is
an upper bound (every decision point of every window, as if the filter kept all). Prompts built from answers
not given yet use typical answer lengths (cast_jax.augment.vlm.pricing), and every answer the typical output
length: the token and cost figures are estimates, by the rules in cast_jax.augment.vlm.pricing.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import ml_collections

from cast_jax.augment import backends, ingest, prompts, stages
from cast_jax.augment.decompose import Segment, decompose
from cast_jax.augment.vlm import STAGES as VLM_STAGES
from cast_jax.augment.vlm import VLMRequest
from cast_jax.augment.vlm.pricing import TYPICAL_DESCRIPTION_CHARS, Estimator

TYPICAL_INSTRUCTIONS = ("move past the red chair on the left",) * 4  # a typical summarize answer: 4 of ~36 characters


@dataclasses.dataclass
class StageEstimate:
    requests: int = 0
    exact: bool = True
    input_tokens: int = 0
    output_tokens: int = 0
    cost_usd: float = 0.0

    def add(self, request: VLMRequest, estimator: Estimator) -> None:
        e = estimator(request)
        self.requests += 1
        self.input_tokens += e.input_tokens
        self.output_tokens += e.output_tokens
        self.cost_usd += e.cost_usd


def estimate(config: ml_collections.ConfigDict) -> dict[str, Any]:
    """{"stages": {stage: StageEstimate as a dict}, "trajectories", "frames", "model", "price"}; reads only `src`."""
    from cast_jax.augment import pipeline

    pipeline.check_config(config)
    src = Path(config.src).resolve()
    estimator = backends.estimator(config)
    ctx = stages.Context(config, Path(config.out), None, None, {})  # type: ignore[arg-type]  # no VLM, no actions
    out = {stage: StageEstimate() for stage in VLM_STAGES}
    out["filter"].exact = out["counterfactual"].exact = False
    frames = 0
    k = config.describe_every
    for traj_id, path in ingest.discover(src):
        try:
            traj = ingest.read(traj_id, path)
        except ingest.BadInputTrajectory:
            if config.on_bad == "error":
                raise
            continue
        frames += len(traj)
        ctx.trajectories[traj.id] = traj
        segments = decompose(traj.positions, traj.yaws, waypoint_spacing=traj.spacing)
        ctx.segments[traj.id] = [Segment(s.start, s.end, s.command) for s in segments]
        image = traj.image(0)  # every frame of a trajectory has the same size: one image stands for all
        for t in stages.described_frames(ctx, traj):
            out["describe"].add(prompts.describe_request(image, image, {"trajectory": traj.id, "frames": [t - k, t]}),
                                estimator)
        for start, end in stages.windows(ctx, traj):
            ref = {"trajectory": traj.id, "start": start, "end": end}
            described = len(range(start + k, end + 1, k))
            out["summarize"].add(prompts.summarize_request(["x" * TYPICAL_DESCRIPTION_CHARS] * described, ref),
                                 estimator)
            window = stages.window_segments(ctx, traj.id, start, end)
            if not window:
                continue
            out["filter"].add(prompts.filter_request(TYPICAL_INSTRUCTIONS, [s.command for s in window], ref),
                              estimator)
            for point in stages.decision_points(ctx, traj.id, start, end):
                out["counterfactual"].add(prompts.counterfactual_request(
                    image, point.before, TYPICAL_INSTRUCTIONS, point.executed,
                    {"trajectory": traj.id, "frame": point.frame}), estimator)
    return {"stages": {s: dataclasses.asdict(e) for s, e in out.items()}, "trajectories": len(ctx.segments),
            "frames": frames, "backend": config.vlm.backend, "model": backends.model(config),
            "mode": config.vlm.mode, "price": dataclasses.asdict(estimator.price)}


def describe(result: dict[str, Any]) -> str:
    """The dry run's printout."""
    price = result["price"]
    lines = [f"dry run: nothing sent. {result['trajectories']} trajectories, {result['frames']} frames; backend "
             f"{result['backend']} {result['model']} ({result['mode']}), assumed ${price['input_per_mtok']:g} / "
             f"${price['output_per_mtok']:g} per million input / output tokens, {price['thinking_tokens']} "
             "thinking tokens per answer"]
    total = StageEstimate()
    for stage, e in result["stages"].items():
        bound = "exact" if e["exact"] else "at most"
        lines.append(f"{stage}: {e['requests']} requests ({bound}), ~{e['input_tokens']} input + "
                     f"~{e['output_tokens']} output tokens, ~${e['cost_usd']:.4f}")
        total.requests += e["requests"]
        total.input_tokens += e["input_tokens"]
        total.output_tokens += e["output_tokens"]
        total.cost_usd += e["cost_usd"]
    lines.append(f"total: at most {total.requests} requests, ~{total.input_tokens} input + ~{total.output_tokens} "
                 f"output tokens, estimated cost at most ~${total.cost_usd:.2f}")
    return "\n".join(lines)
