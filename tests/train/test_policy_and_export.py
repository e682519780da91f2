"""A trained tiny run used later: policies.load, the synthetic-world evaluator's hook, and the HF export."""

from __future__ import annotations

import dataclasses
import json

import ml_collections
import numpy as np
import pytest

from cast_jax import policies
from cast_jax.policies.checkpoint import RunNotFoundError, open_run
from cast_jax.tasks import synthetic
from tests.models.conftest import context_dependent

INSTRUCTIONS = ["turn left", "go forward", "stop"]


def _images() -> list[np.ndarray]:
    rng = np.random.default_rng(0)
    return [rng.integers(0, 255, (28, 28, 3), dtype=np.uint8), np.full((40, 30, 3), 200, np.uint8)]


@pytest.fixture(scope="module")
def policy(reference_run):
    return policies.load(reference_run)


def test_act_returns_the_unnormalized_chunk(policy):
    for image in _images():
        chunk = policy.act(image, "turn left")
        assert chunk.shape == (8, 2) and chunk.dtype == np.float32 and np.isfinite(chunk).all()
    # The synthetic datasets' normalization is the identity: the chunk is the decoded bin centres.
    tokens = policy.act_tokens(_images()[0], "turn left")
    expected, valid = policy.action_tokenizer.decode(tokens)
    assert valid.all()
    np.testing.assert_allclose(policy.act(_images()[0], "turn left"), expected)


def test_load_picks_a_step_and_rejects_missing_ones(reference_run):
    assert open_run(reference_run).step == 30
    assert open_run(reference_run, step=20).step == 20
    with pytest.raises(FileNotFoundError, match=r"no checkpoint for step 7; available: \[10, 20, 25, 30\]"):
        open_run(reference_run, step=7)
    with pytest.raises(RunNotFoundError, match=r"no checkpoint in .*python -m cast_jax.train"):
        policies.load(reference_run.parent / "never_trained")


def test_inference_restores_parameters_only(reference_run, policy):
    """The restored tree is exactly the parameter tree: no optimizer moments, no step, no EMA copy."""
    import jax

    run = open_run(reference_run)
    abstract = policies.VLAPolicy.abstract_params(run.metadata)
    restored = run.restore_params(abstract)
    assert jax.tree.structure(restored) == jax.tree.structure(abstract)
    paths = [jax.tree_util.keystr(p) for p, _ in jax.tree_util.tree_leaves_with_path(restored)]
    assert not any(k in p for p in paths for k in ("opt_state", "mu", "nu", "count", "ema", "step"))
    assert set(restored) == {"img", "llm"}


def test_evaluator_loads_a_workdir(reference_run, policy):
    from cast_jax.evaluate import resolve_policy

    act = resolve_policy(str(reference_run))
    image = _images()[0]
    np.testing.assert_array_equal(act(image, "go forward"), policy.act(image, "go forward"))


def test_the_evaluator_can_override_the_decoding_rule(reference_run):
    from cast_jax import cli, policies
    from cast_jax.evaluate import resolve_policy

    image = _images()[0]
    median = policies.load(str(reference_run), decoding="median")
    assert median.decoding == "median"
    np.testing.assert_array_equal(resolve_policy(str(reference_run), "median")(image, "go forward"),
                                  median.act(image, "go forward"))
    with pytest.raises(cli.UsageError, match=r"--decoding=mean: unknown rule; expected one of argmax, median"):
        resolve_policy(str(reference_run), "mean")
    with pytest.raises(ValueError, match="unknown decoding rule 'mean'"):
        policies.load(str(reference_run), decoding="mean")


def test_the_evaluator_can_pick_a_checkpoint_step(reference_run):
    from cast_jax import cli, policies
    from cast_jax.evaluate import resolve_policy

    image = _images()[0]
    earlier = policies.load(str(reference_run), step=20)
    np.testing.assert_array_equal(resolve_policy(str(reference_run), step=20)(image, "go forward"),
                                  earlier.act(image, "go forward"))
    with pytest.raises(FileNotFoundError, match=r"no checkpoint for step 7; available: \[10, 20, 25, 30\]"):
        resolve_policy(str(reference_run), step=7)
    with pytest.raises(cli.UsageError, match="--step applies to a checkpoint folder"):
        resolve_policy("forward", step=20)


@pytest.mark.parametrize("instruction", INSTRUCTIONS)
def test_prompts_use_the_training_layout(policy, instruction):
    assert instruction in synthetic.INSTRUCTIONS
    prompt = policy.inputs(_images()[0][None], [instruction])
    assert prompt.input_mask.sum() == len(policy.encoder.text.encode(instruction)) + 2


def test_greedy_decoding_sees_what_training_sees(reference_run, policy):
    """Train/serve consistency of the prompt layout: with its own greedy chunk teacher-forced into the training
    layout, the training forward's argmax over the action tokens, at every suffix position, is the decoded token.
    (The 30-step run emits one bin everywhere, hence `context_dependent`.)"""
    from cast_jax.tasks.base import build_task

    run = open_run(reference_run)
    task, params = build_task(ml_collections.ConfigDict(run.config), run.metadata), context_dependent(policy.params)
    batch = next(iter(task.eval_stream(0, 1)))
    decoded = np.asarray(task._generate(params, task.prompt_only(batch)))  # [B, H*D]
    start = np.argmax(batch.loss_mask, axis=1)
    columns = start[:, None] + np.arange(decoded.shape[1])[None]
    tokens = batch.tokens.copy()
    np.put_along_axis(tokens, columns, decoded, axis=1)
    logits, _, _ = task._suffix_logits(params, dataclasses.replace(batch, tokens=tokens))
    allowed = task.action_tokenizer.token_ids()
    forced = allowed[np.argmax(np.asarray(logits[:, :-1])[..., allowed], axis=-1)]
    assert len(np.unique(decoded)) > 3  # a constant output would make the comparison weak
    np.testing.assert_array_equal(forced, decoded)


@pytest.mark.parity
def test_hf_export_greedy_decoding_matches_act(reference_run, policy, tmp_path):
    torch = pytest.importorskip("torch")
    transformers = pytest.importorskip("transformers")
    from cast_jax.export_hf import export

    out = export(str(reference_run), str(tmp_path / "hf"))
    stats = json.loads((out / "dataset_statistics.json").read_text())
    assert list(stats["action_normalization"]) == list(policy.normalizations)
    assert json.loads((out / "action_tokenizer.json").read_text())["num_bins"] == 32
    model = transformers.PaliGemmaForConditionalGeneration.from_pretrained(out).eval()
    num_patches = policy.model_config.vision.num_patches
    first, bins = policy.action_tokenizer.first_token_id, policy.action_tokenizer.num_bins
    suppress = [i for i in range(policy.model_config.vocab_size) if not first <= i < first + bins]
    for image in _images():
        for instruction in INSTRUCTIONS:
            prompt = policy.inputs(image[None], [instruction])
            ids = prompt.tokens[0][prompt.input_mask[0]]
            input_ids = torch.tensor([[policy.model_config.vocab.image_token_id] * num_patches + ids.tolist()])
            pixels = policy.preprocess_image(image).astype(np.float32) / 127.5 - 1.0
            with torch.no_grad():
                generated = model.generate(
                    input_ids=input_ids, attention_mask=torch.ones_like(input_ids),
                    token_type_ids=torch.zeros_like(input_ids),
                    pixel_values=torch.tensor(pixels).permute(2, 0, 1)[None],
                    max_new_tokens=policy.action_tokenizer.num_tokens, do_sample=False, suppress_tokens=suppress)
            hf_tokens = generated[0, input_ids.shape[1]:].numpy()
            np.testing.assert_array_equal(hf_tokens, policy.act_tokens(image, instruction))


def test_init_from_an_exported_run_restores_its_weights(reference_run, session_dirs, policy, tmp_path):
    import jax

    from cast_jax.export_hf import export
    from cast_jax.tasks.base import build_task
    from cast_jax.train import loop
    from cast_jax.train import state as state_lib

    from .conftest import tiny_config

    out = export(str(reference_run), str(tmp_path / "hf"))
    config = tiny_config(tmp_path / "new", session_dirs["cache"], init_from=str(out))
    task = build_task(config)
    run = loop.build(config, task)
    state = state_lib.init_sharded(task.init_params, run.tx, jax.random.PRNGKey(1), False, run.shardings)
    loaded = task.load_pretrained(state.params)
    jax.tree.map(lambda a, b: np.testing.assert_array_equal(np.asarray(a), np.asarray(b)), loaded, policy.params)
    assert all(jax.tree.leaves(jax.tree.map(lambda a, s: a.sharding == s, loaded, run.shardings.params)))


@pytest.mark.parity
def test_hf_export_used_the_hugging_face_way_gives_the_actions_of_act(reference_run, policy, tmp_path):
    """The exported run, whose tokenizer is one cast_jax trained ("\\n" not at PaliGemma's 108), used as its files
    say: AutoProcessor on an image and the prompt gives the pixels and tokens `policy.act` feeds the model, and
    greedy `generate` restricted to the action tokens, decoded with action_tokenizer.json and un-normalized with
    dataset_statistics.json, gives `policy.act`'s chunk."""
    torch = pytest.importorskip("torch")
    transformers = pytest.importorskip("transformers")
    from cast_jax.export_hf import export
    from cast_jax.tokenizers.vocab import NEWLINE_ID
    from tests.weights.test_processor import decode_with_action_tokenizer_json

    assert policy.encoder.text.newline_id != NEWLINE_ID
    out = export(str(reference_run), str(tmp_path / "hf"))
    processor = transformers.AutoProcessor.from_pretrained(out)
    model = transformers.PaliGemmaForConditionalGeneration.from_pretrained(out).eval()
    spec = json.loads((out / "action_tokenizer.json").read_text())
    normalizations = json.loads((out / "dataset_statistics.json").read_text())["action_normalization"]
    stats = next(iter(normalizations.values()))  # the first training dataset's, as `policies.load` picks
    action_ids = range(spec["first_token_id"], spec["first_token_id"] + spec["num_bins"])
    suppress = [i for i in range(model.config.text_config.vocab_size) if i not in action_ids]
    image = policy.preprocess_image(_images()[0])  # at the model's resolution
    num_patches = policy.model_config.vision.num_patches
    for instruction in INSTRUCTIONS:
        prompt = policy.tokenizer.prompt_template.format(instruction=instruction)
        inputs = processor(images=image, text=prompt, return_tensors="pt")
        np.testing.assert_allclose(inputs["pixel_values"][0].numpy().transpose(1, 2, 0), image / 127.5 - 1,
                                   atol=1e-6)
        ours = policy.inputs(image[None], [instruction])
        ids = ours.tokens[0][ours.input_mask[0]].tolist()
        expected = [policy.model_config.vocab.image_token_id] * num_patches + ids
        assert inputs["input_ids"][0].tolist() == expected  # the tokenizer's own "\\n" ends both
        assert (inputs["token_type_ids"] == 0).all() and inputs["attention_mask"].all()
        with torch.no_grad():
            generated = model.generate(**inputs, max_new_tokens=spec["horizon"] * spec["action_dim"],
                                       do_sample=False, suppress_tokens=suppress)
        tokens = generated[0, inputs["input_ids"].shape[1]:].numpy()
        np.testing.assert_array_equal(tokens, policy.act_tokens(image, instruction))
        chunk = decode_with_action_tokenizer_json(tokens, spec) * np.array(stats["scale"]) + np.array(stats["center"])
        np.testing.assert_allclose(chunk, policy.act(image, instruction), atol=1e-5)
