"""CAST augmentation pipeline (``python -m cast_jax.augment --config=augment[:VARIANT]``).

Variants:
  (none), nav  the paper's numbers: a description every 3rd frame, windows of 10-30 described frames.
  tiny         small windows and splits for tests on 30-50 frame generated trajectories.
  demo         what python -m cast_jax.demo runs for nav:demo: windows of 12-28 frames (2.4-5.6 m).
  sim          what it runs for nav:sim: windows of 20-60 frames (4-12 m), as far as the benchmark's goals.
  manip        manipulation: tabletop (Bridge-layout) demonstrations with their task and subtask labels; the
               manipulation counterfactual prompt (prompts.MANIP_COUNTERFACTUAL_PROMPT) at every subtask
               boundary, answered by the tabletop oracle (vlm.backend=tabletop_oracle, from src/scenes.json)
               or a network VLM; the counterfactual actions come from a manipulation atomic policy
               (--config=atomic:manip).

Fields listed in `RESUMABLE_FIELDS` (cast_jax.augment.pipeline) may change between a run and its
resume; every other field is recorded in DIR/manifest.json and must match.
"""

from __future__ import annotations

import ml_collections


def get_config(variant: str | None = None) -> ml_collections.ConfigDict:
    c = ml_collections.ConfigDict()
    c.src = ""  # GNM-layout root: <src>/<dataset>/<trajectory>/{0.jpg.., traj_data.pkl}
    c.out = ""  # output folder: stage rows, VLM answers, tfds/<name>, report.{json,md}
    c.name = "cast_augmented"  # TFDS dataset name under <out>/tfds
    c.atomic_policy = ""  # workdir of a trained atomic-policy run (--config=atomic)
    # Who draws the counterfactual actions: atomic_policy (CAST) | planner (the synthetic world's collision-checked
    # canonical motion of each command: a privileged ablation, for generated trajectories only).
    c.counterfactual_actions = "atomic_policy"
    c.seed = 0  # windows, counterfactual action samples and the train/val split
    c.on_bad = "error"  # error | skip: a bad trajectory stops the run, or is counted and left out

    c.describe_every = 3  # K: describe frame pairs (t - K, t) for t = K, 2K, ...
    c.window_min = 10  # hindsight windows span this many described frames at least ...
    c.window_max = 30  # ... and at most
    c.windows_per_trajectory = 4  # random windows drawn per trajectory (repeats are drawn once)

    # Decision points (where counterfactual branches start): every atomic segment's start (0, the paper's), or also
    # every k-th frame inside a segment (k > 0; the executed command there is the rest of the segment's motion).
    # On nav:sim's v7 data, k = 3 gave 2.5x the counterfactual episodes but no better closed loop at 4000 steps
    # (4/81 vs 11/81 on benchmark seed 1), so the variants keep 0.
    c.decision_stride = 0
    c.counterfactual_prefix = -1  # observed frames before the branch; -1 = from the window start
    # Source poses kept (unobserved, no image) after each hindsight window and atomic segment, so the chunks of
    # their last frames are the motion that followed (up to this many steps), not padding; 0 = none.
    c.future_steps = 8
    c.val_fraction = 0.1  # share of trajectories in the val split
    # Also write every navigation episode's mirror image (frames flipped, y and yaw negated, "left" <-> "right" in
    # the language; cast_jax.data.mirror), so an object's name alone no longer tells the direction to it. On nav:sim's
    # v7 data (4000 steps) the colour word then mostly makes no difference (both names of a pair head the same way
    # at 81% of the grounding probe's poses), the object is not found (45%, chance 50%), closed loop 6/81 vs 11/81.
    c.mirror_episodes = False

    c.vlm = ml_collections.ConfigDict()
    # oracle | noisy_oracle (answers from the generated scenes) | gemini | openai (any OpenAI-compatible endpoint)
    c.vlm.backend = "oracle"
    c.vlm.accuracy_hindsight = 0.6  # noisy_oracle only
    c.vlm.accuracy_counterfactual = 0.7  # noisy_oracle only
    c.vlm.seed = 0  # noisy_oracle only
    c.vlm.batch_size = 64  # requests per backend call (gemini batch mode: per batch job)
    # gemini and openai only; keys come from GEMINI_API_KEY / GOOGLE_API_KEY or OPENAI_API_KEY, or api_key_file.
    c.vlm.model = ""  # "" = gemini-2.5-pro (gemini) or gpt-4o-mini (openai)
    c.vlm.base_url = ""  # "" = the provider's; e.g. http://localhost:8000/v1 for vLLM, :11434/v1 for Ollama
    c.vlm.mode = "online"  # gemini: online (one request at a time) | batch (the Batch API, half price, hours)
    c.vlm.api_key_file = ""  # a file holding the key (never copied anywhere)
    c.vlm.vertex_project = ""  # gemini on Vertex AI (application-default credentials) instead of an API key
    c.vlm.vertex_location = "us-central1"
    c.vlm.max_cost_usd = 0.0  # the folder's budget (reruns included): stop before a request would pass it; 0 = none
    c.vlm.concurrency = 4  # requests in flight
    c.vlm.rpm = 0  # requests per minute; 0 = no limit
    c.vlm.tpm = 0  # estimated tokens per minute; 0 = no limit
    c.vlm.max_attempts = 6  # tries per request on 429 / 5xx / timeouts / dropped connections
    c.vlm.retry_base_s = 1.0  # backoff: uniform in [0, retry_base_s * 2**try], at least the Retry-After
    c.vlm.max_reasks = 2  # re-asks after an invalid answer (the error stated), then the request is rejected
    c.vlm.timeout_s = 120.0  # per HTTP request
    c.vlm.poll_s = 30.0  # gemini batch: seconds between job polls
    c.vlm.price_input_per_mtok = -1.0  # USD per million input tokens; -1 = cast_jax.augment.vlm.pricing.PRICES
    c.vlm.price_output_per_mtok = -1.0  # USD per million output tokens; -1 = the table

    c.progress = True  # tqdm bars on the long stages

    if variant in (None, "", "nav"):
        return c
    if variant == "tiny":
        c.window_min, c.window_max, c.windows_per_trajectory = 4, 8, 2
        c.val_fraction = 0.34
        c.vlm.batch_size = 16
        c.progress = False
        return c
    if variant == "demo":  # python -m cast_jax.demo: 40-120 frame explorer runs, short windows (~3-7 s)
        c.describe_every = 2
        c.window_min, c.window_max, c.windows_per_trajectory = 6, 14, 6
        return c
    if variant == "sim":  # nav:sim: the benchmark's goals are 5-12 m away, so are the windows' ends
        c.describe_every = 2
        c.window_min, c.window_max, c.windows_per_trajectory = 10, 30, 6
        return c
    if variant == "manip":
        c.domain = "manip"  # only this variant has the field: navigation manifests stay as they were
        # src: a tabletop dataset folder (python -m cast_jax.tabletop.dataset): tfds/<source_name>/1.0.0,
        # embodied_features.json (per-step subtask labels), scenes.json (the tabletop oracle's truth).
        c.source_name = "tabletop"
        c.source_splits = "train,val"  # read in this order
        # Each episode stays in the split it was read from ("train" -> train, any other -> val; val_fraction unused),
        # so the Standard arm, trained on the source's splits, holds out the same originals as the CAST arm.
        c.keep_source_split = True
        c.labels = ""  # "" = <src>/embodied_features.json
        c.vlm.backend = "tabletop_oracle"
        c.counterfactual_prefix = 8  # observed frames before the branch frame kept in a counterfactual episode
        return c
    raise ValueError(f"unknown augment variant {variant!r}; known: nav, tiny, demo, sim, manip")
