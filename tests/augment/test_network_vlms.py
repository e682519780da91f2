"""The network backends against fake servers on 127.0.0.1 (tests/augment/fake_vlm_servers.py): faults in 30% of
requests, the answer store as a per-request cache, the cost guard, the dry run, failures, and keys kept secret."""

from __future__ import annotations

import json
import logging
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest

from cast_jax import cli
from cast_jax.augment import backends, pipeline
from cast_jax.augment.__main__ import main
from cast_jax.augment.vlm import OracleBackend, ValidatingBackend
from cast_jax.train.config_loading import config_from_args, split_config_args

from .conftest import REPO, rows, subprocess_env
from .fake_vlm_servers import FakeVLM, OracleAnswers, gemini_server, grep, openai_server

SECRET = "sk-test-SECRET-0123456789abcdef"
VLM_STAGES = ("describe", "summarize", "filter", "counterfactual")
# Fast retries and timeouts for the fake server (its timeouts sleep 1 s).
FAST = ["--config.vlm.retry_base_s=0.05", "--config.vlm.timeout_s=0.5", "--config.vlm.concurrency=4"]


def base_args(src: Path, out: Path, *extra: str) -> list[str]:
    return ["--config=augment:tiny", f"--config.src={src}", f"--config.out={out}",
            "--config.counterfactual_actions=planner", *extra]


@pytest.fixture(scope="session")
def oracle_run(src: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[dict[str, Any], Path]:
    """The oracle's answers by wire key, and the folder of the oracle run that asked them."""
    out = tmp_path_factory.mktemp("network_reference") / "out"
    recorder = OracleAnswers(ValidatingBackend(OracleBackend(root=src)))
    make = backends.make
    backends.make = lambda config, src, answers, guard=None: recorder
    try:
        spec, overrides, _ = split_config_args(base_args(src, out))
        pipeline.run(config_from_args(spec, overrides))
    finally:
        backends.make = make
    return recorder.table, out


def _strip_correct(value: Any) -> Any:
    """Rows less the oracle-only "correct" labels (a real VLM does not know them)."""
    if isinstance(value, dict):
        return {k: _strip_correct(v) for k, v in value.items() if k != "correct"}
    if isinstance(value, list):
        return [_strip_correct(v) for v in value]
    return value


def assert_same_rows(out: Path, reference: Path) -> None:
    for stage in (*VLM_STAGES, "actions"):
        assert _strip_correct(rows(out, stage)) == _strip_correct(rows(reference, stage)), stage


def openai_args(src: Path, out: Path, url: str, *extra: str) -> list[str]:
    return base_args(src, out, "--config.vlm.backend=openai", f"--config.vlm.base_url={url}/v1",
                     "--config.vlm.model=fake-model", *FAST, *extra)


@pytest.mark.slow
def test_openai_with_30_percent_faults_answers_every_request_once(
        src: Path, oracle_run: tuple[dict, Path], tmp_path: Path, capsys: pytest.CaptureFixture,
        caplog: pytest.LogCaptureFixture, monkeypatch: pytest.MonkeyPatch) -> None:
    table, reference = oracle_run
    monkeypatch.setenv("OPENAI_API_KEY", SECRET)
    caplog.set_level(logging.DEBUG)
    state = FakeVLM(table, rate=0.3, seed=1)
    out = tmp_path / "out"
    with openai_server(state) as url:
        assert cli.run(main, openai_args(src, out, url)) == 0, capsys.readouterr().err
        assert set(state.injected) == set(state.faults), state.injected  # every kind of fault happened
        assert set(state.successes) == set(table) and set(state.successes.values()) == {1}
        assert state.auth_headers == {f"Bearer {SECRET}"}
        assert_same_rows(out, reference)
        from cast_jax.augment import score

        assert all(r["accuracy"] == 1.0 for stage, r in score.score(out).items() if stage != "describe")
        usage = json.loads((out / "report.json").read_text())["vlm_usage"]
        assert usage["answers"] >= len(table) and usage["unanswered"] == 0 and usage["input_tokens"] > 0

        # A rerun answers everything from the store: nothing is sent.
        sent = state.requests
        assert cli.run(main, openai_args(src, out, url)) == 0
        assert state.requests == sent
    captured = capsys.readouterr()
    assert SECRET not in captured.out + captured.err + caplog.text
    assert grep(out, SECRET) == []


def stored_cost(out: Path) -> float:
    """What the stored answers cost, as the provider reported it."""
    return sum(json.loads(line)["response"]["cost_usd"] for p in (out / "vlm_answers").glob("*.jsonl")
               if p.name != "failed.jsonl" for line in p.read_text().splitlines())


@pytest.mark.slow
def test_cost_guard_stops_before_the_budget_and_a_rerun_finishes(
        src: Path, oracle_run: tuple[dict, Path], tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    table, reference = oracle_run
    out, prices = tmp_path / "out", ["--config.vlm.price_input_per_mtok=100", "--config.vlm.price_output_per_mtok=100"]
    state = FakeVLM(table)
    with openai_server(state) as url:
        assert cli.run(main, [*openai_args(src, out, url, *prices), "--dry_run"]) == 0
        dry = capsys.readouterr().out
        total = float(dry.rsplit("$", 1)[1])
        budget = total / 3
        assert state.requests == 0
        code = cli.run(main, openai_args(src, out, url, *prices, f"--config.vlm.max_cost_usd={budget}"))
        err = capsys.readouterr().err
        assert code == cli.INPUT_ERROR_EXIT and "max_cost_usd" in err and "stopped before sending" in err
        assert 0 < state.requests < len(table)
        assert stored_cost(out) <= budget
        assert sum(state.successes.values()) == state.requests  # every answer sent was stored
        # The budget is the folder's: a rerun under it stops again, the spend of both runs within it.
        code = cli.run(main, openai_args(src, out, url, *prices, f"--config.vlm.max_cost_usd={budget}"))
        assert code == cli.INPUT_ERROR_EXIT and "stopped before sending" in capsys.readouterr().err
        assert stored_cost(out) <= budget
        assert cli.run(main, openai_args(src, out, url, *prices)) == 0, capsys.readouterr().err
    assert set(state.successes) == set(table) and set(state.successes.values()) == {1}
    assert_same_rows(out, reference)


def test_dry_run_sends_nothing(src: Path, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    state = FakeVLM({})
    with openai_server(state) as url:
        assert cli.run(main, [*openai_args(src, tmp_path / "out", url), "--dry_run"]) == 0
    printed = capsys.readouterr().out
    assert state.requests == 0 and not (tmp_path / "out").exists()
    for stage, bound in (("describe", "exact"), ("summarize", "exact"), ("filter", "at most"),
                         ("counterfactual", "at most")):
        assert f"{stage}: " in printed and f"requests ({bound})" in printed.split(f"{stage}: ")[1].splitlines()[0]


def test_unreachable_endpoint_records_failures_and_says_rerun(src: Path, tmp_path: Path,
                                                               capsys: pytest.CaptureFixture) -> None:
    state = FakeVLM({})
    with openai_server(state) as url:
        pass  # the port is closed again: nothing listens there
    out = tmp_path / "out"
    code = cli.run(main, openai_args(src, out, url, "--config.vlm.max_attempts=2", "--config.vlm.retry_base_s=0.01"))
    err = capsys.readouterr().err
    assert code == cli.INPUT_ERROR_EXIT
    assert "describe requests got no answer" in err and "rerun the same command" in err, err
    failures = [json.loads(line) for line in (out / "vlm_answers" / "failed.jsonl").read_text().splitlines()]
    assert failures and all(f["kind"] == "failed" and "connection" in f["reason"] for f in failures)
    assert not (out / "rows" / "describe.jsonl").exists() or not rows(out, "describe")


def test_config_errors_name_the_field_and_the_key_variables(src: Path, tmp_path: Path,
                                                            capsys: pytest.CaptureFixture,
                                                            monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("OPENAI_API_KEY", raising=False)
    cases = [(["--config.vlm.backend=claude"], "--config.vlm.backend='claude': expected oracle or noisy_oracle"),
             (["--config.vlm.backend=openai", "--config.vlm.mode=batch"], "--config.vlm.mode='batch'"),
             (["--config.vlm.backend=openai", "--config.vlm.base_url=https://api.example.com/v1"], "OPENAI_API_KEY")]
    for extra, message in cases:
        assert cli.run(main, base_args(src, tmp_path / "out", *extra)) == cli.INPUT_ERROR_EXIT
        assert message in capsys.readouterr().err


@pytest.mark.slow
def test_score_measures_the_noisy_oracles_accuracy(src: Path, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    from cast_jax.augment import score

    out = tmp_path / "out"
    args = base_args(src, out, "--config.vlm.backend=noisy_oracle", "--config.vlm.accuracy_hindsight=0.6",
                     "--config.vlm.accuracy_counterfactual=0.7")
    assert cli.run(main, args) == 0, capsys.readouterr().err
    recorded = json.loads((out / "report.json").read_text())["label_accuracy"]  # from the oracle's own truth
    scored = score.score(out)
    for stage, field in (("summarize", "summarize"), ("filter", "filter"), ("counterfactual", "counterfactual_pairs")):
        assert scored[stage]["labels"] == recorded[field]["labels"]
        assert scored[stage]["accuracy"] == pytest.approx(recorded[field]["accuracy"], abs=1e-4), stage
    assert 0.3 < scored["counterfactual"]["accuracy"] < 0.95  # about the 0.7 asked for, on a few dozen pairs
    assert cli.run(score.main, [f"--out={out}"]) == 0
    printed = capsys.readouterr().out
    assert "describe: free text, not scored" in printed and "counterfactual: " in printed


def gemini_args(src: Path, out: Path, url: str, *extra: str) -> list[str]:
    return base_args(src, out, "--config.vlm.backend=gemini", f"--config.vlm.base_url={url}", *FAST, *extra)


@pytest.mark.slow
def test_gemini_online_with_30_percent_faults(src: Path, oracle_run: tuple[dict, Path], tmp_path: Path,
                                              capsys: pytest.CaptureFixture, caplog: pytest.LogCaptureFixture,
                                              monkeypatch: pytest.MonkeyPatch) -> None:
    table, reference = oracle_run
    monkeypatch.setenv("GEMINI_API_KEY", SECRET)
    monkeypatch.delenv("GOOGLE_API_KEY", raising=False)
    caplog.set_level(logging.DEBUG)
    state, out = FakeVLM(table, rate=0.3, seed=2), tmp_path / "out"
    with gemini_server(state) as url:
        assert cli.run(main, gemini_args(src, out, url, "--config.vlm.timeout_s=2")) == 0, capsys.readouterr().err
    assert set(state.successes) == set(table) and set(state.successes.values()) == {1}
    assert len(state.injected) >= 5, state.injected
    assert_same_rows(out, reference)
    captured = capsys.readouterr()
    assert SECRET not in captured.out + captured.err + caplog.text and grep(out, SECRET) == []


@pytest.mark.slow
def test_gemini_batch_killed_while_polling_resumes_the_same_job(
        src: Path, oracle_run: tuple[dict, Path], tmp_path: Path,
        capsys: pytest.CaptureFixture, monkeypatch: pytest.MonkeyPatch) -> None:
    table, reference = oracle_run
    monkeypatch.setenv("GEMINI_API_KEY", SECRET)
    batch = ["--config.vlm.mode=batch", "--config.vlm.poll_s=0.3", "--config.vlm.batch_size=1000"]
    env = {**subprocess_env(), "GEMINI_API_KEY": SECRET}
    uninterrupted = FakeVLM(table, rate=0.3, seed=3, faults=("truncated", "schema", "executed", "500"))
    with gemini_server(uninterrupted) as url:
        assert cli.run(main, gemini_args(src, tmp_path / "whole", url, *batch)) == 0, capsys.readouterr().err
    killed = FakeVLM(table, rate=0.3, seed=3, faults=uninterrupted.faults)
    killed.lost_create_replies = 1  # the first job is made but its create's reply lost: found, not made again
    out = tmp_path / "out"
    with gemini_server(killed) as url:
        process = subprocess.Popen([sys.executable, "-m", "cast_jax.augment", *gemini_args(src, out, url, *batch)],
                                   cwd=REPO, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        deadline = time.monotonic() + 120
        while killed.polls["job2"] < 1 and time.monotonic() < deadline:  # polling describe's re-ask job
            time.sleep(0.05)
        assert killed.batch_jobs_created >= 1, "the run did not submit a batch job"
        os.kill(process.pid, signal.SIGKILL)
        process.wait()
        jobs_file = out / "vlm_answers" / "gemini_batch_jobs.json"
        jobs = json.loads(jobs_file.read_text())
        assert len(jobs) == killed.batch_jobs_created  # every job was saved before it was polled
        # As if killed after creating the last job but before saving its name: the rerun finds it by display name.
        last = max(jobs, key=lambda d: int(d.split("-")[2]))
        jobs[last]["name"] = None
        jobs_file.write_text(json.dumps(jobs))
        assert cli.run(main, gemini_args(src, out, url, *batch)) == 0, capsys.readouterr().err
    assert killed.batch_jobs_created == uninterrupted.batch_jobs_created
    assert set(killed.successes) == set(table) and set(killed.successes.values()) == {1}
    assert_same_rows(out, reference)
    assert_same_rows(tmp_path / "whole", reference)
    assert grep(out, SECRET) == []


@pytest.mark.slow
def test_openai_killed_mid_stage_resumes_without_paying_twice(
        src: Path, oracle_run: tuple[dict, Path], tmp_path: Path,
        capsys: pytest.CaptureFixture) -> None:
    table, reference = oracle_run
    # The server holds requests after 20 answers, so the kill comes with every sent answer stored and the
    # workers' requests in flight unanswered (an answer on the wire at a kill is lost, whoever the client).
    state, out = FakeVLM(table, rate=0.3, seed=4, hold_after=20), tmp_path / "out"
    store = out / "vlm_answers" / "describe.jsonl"

    def stored() -> int:  # complete lines of answers the server gave (not copies of them)
        lines = store.read_bytes().split(b"\n")[:-1] if store.exists() else []
        return sum(b'"same_as"' not in line for line in lines)

    with openai_server(state) as url:
        process = subprocess.Popen([sys.executable, "-m", "cast_jax.augment", *openai_args(src, out, url)], cwd=REPO,
                                   env=subprocess_env(), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        deadline = time.monotonic() + 120
        while not 20 <= sum(state.successes.values()) <= stored() and time.monotonic() < deadline:  # inside describe
            time.sleep(0.01)
        os.kill(process.pid, signal.SIGKILL)
        process.wait()
        state.release()
        assert 20 <= sum(state.successes.values()) < len(table)
        assert cli.run(main, openai_args(src, out, url)) == 0, capsys.readouterr().err
    assert set(state.successes) == set(table) and set(state.successes.values()) == {1}  # none paid twice
    assert_same_rows(out, reference)


@pytest.mark.slow
def test_dry_run_on_200_trajectories_counts_per_stage_and_sends_nothing(tmp_path: Path,
                                                                        capsys: pytest.CaptureFixture) -> None:
    from cast_jax.sim.generate import generate

    src = tmp_path / "data"
    generate(src, num_trajectories=200, seed=5, image_size=16, min_frames=30, max_frames=36, progress=False)
    state = FakeVLM({})
    with openai_server(state) as url:
        assert cli.run(main, [*openai_args(src, tmp_path / "out", url), "--dry_run"]) == 0
    printed = capsys.readouterr().out
    assert state.requests == 0 and "200 trajectories" in printed
    describe = int(printed.split("describe: ")[1].split(" requests")[0])
    assert describe >= 200 * 9  # 30+ frames, one described every 3rd
    assert "estimated cost at most" in printed
