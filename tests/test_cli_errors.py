"""Every command-line entry point reports bad input as one ``error: ...`` line and exit code 2, no traceback.

The subprocess tests run each CLI as a user would (``python -m cast_jax.X`` from the repository root; all
of them fail before importing the model stack, so the file takes seconds); the in-process ones pin down
`cli.run` itself.
"""

from __future__ import annotations

import os
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import pytest

from cast_jax import cli
from cast_jax.errors import ConfigError, InputError

REPO = Path(__file__).resolve().parents[1]


def _run(args: list[str], tmp_path: Path, debug: bool = False) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k != cli.DEBUG_ENV}
    env.update({"JAX_PLATFORMS": "cpu", "PYTHONPATH": str(REPO), "HOME": str(tmp_path / "home")})
    if debug:
        env[cli.DEBUG_ENV] = "1"
    return subprocess.run([sys.executable, *args], cwd=REPO, env=env, capture_output=True, text=True, timeout=300)


def _error_message(stderr: str) -> str:
    """The ``error: ...`` line and any continuation lines after it (start-up log lines may come before)."""
    lines = stderr.splitlines()
    starts = [i for i, line in enumerate(lines) if line.startswith("error: ")]
    assert len(starts) == 1, stderr
    return "\n".join(lines[starts[0]:])


BAD_INPUTS: dict[str, tuple[Callable[[Path], list[str]], Callable[[Path], list[str]]]] = {
    # name: (command line, what the message must name)
    "train_unknown_field": (lambda t: ["-m", "cast_jax.train", "--config=nav:tiny", "--config.optimizer.lrr=1"],
                            lambda t: ["--config.optimizer.lrr", "unknown field 'lrr'"]),
    "train_unknown_config": (lambda t: ["-m", "cast_jax.train", "--config=nosuchconfig"],
                             lambda t: ["unknown config 'nosuchconfig'", "known configs:"]),
    "train_unknown_variant": (lambda t: ["-m", "cast_jax.train", "--config=nav:nosuchvariant"],
                              lambda t: ["unknown variant 'nosuchvariant'"]),
    "convert_missing_file": (lambda t: ["-m", "cast_jax.convert", f"--src={t / 'missing.npz'}", f"--dst={t / 'o.npz'}"],
                             lambda t: [str(t / "missing.npz")]),
    "evaluate_missing_policy": (lambda t: ["-m", "cast_jax.evaluate", "--policy=/nonexistent", f"--out={t / 'out'}"],
                                lambda t: ["'/nonexistent'", "oracle, forward, random", "no such checkpoint folder"]),
    "generate_negative_count": (lambda t: ["-m", "cast_jax.sim.generate", f"--out={t / 'out'}",
                                           "--num_trajectories=-3"],
                                lambda t: ["num_trajectories must be >= 1, got -3"]),
    "generate_tiny_images": (lambda t: ["-m", "cast_jax.sim.generate", f"--out={t / 'out'}", "--num_trajectories=1",
                                        "--image_size=2"],
                             lambda t: ["image_size must be >= 8 pixels, got 2"]),
    "export_empty_workdir": (lambda t: ["-m", "cast_jax.export_hf", f"--workdir={t}", f"--out={t / 'hf'}"],
                             lambda t: [f"no checkpoint in {t}", "python -m cast_jax.train"]),
    "export_dataset_unknown_format": (lambda t: ["-m", "cast_jax.export_dataset", f"--src={t}", "--format=hdf5",
                                                 f"--out={t / 'out'}"],
                                      lambda t: ["--format=hdf5: unknown format; expected one of rlds, lerobot"]),
    "export_dataset_missing_src": (lambda t: ["-m", "cast_jax.export_dataset", f"--src={t / 'none'}",
                                              "--format=rlds", f"--out={t / 'out'}"],
                                   lambda t: [f"--src={t / 'none'}: no dataset_info.json there"]),
    "demo_unknown_argument": (lambda t: ["-m", "cast_jax.demo", "--bogus=1"], lambda t: ["'--bogus=1'"]),
    "sweep_missing_file": (lambda t: ["launch/sweep.py", "--config=nav:tiny", f"--sweep={t / 'none.py'}",
                                      f"--root={t / 'runs'}"],
                           lambda t: [str(t / "none.py")]),
}


@pytest.mark.parametrize("case", list(BAD_INPUTS))
def test_bad_input_is_one_error_line(case, tmp_path):
    args, named = BAD_INPUTS[case]
    out = _run(args(tmp_path), tmp_path)
    assert out.returncode == cli.INPUT_ERROR_EXIT, out.stderr
    assert "Traceback" not in out.stderr, out.stderr
    message = _error_message(out.stderr)
    for text in named(tmp_path):
        assert text in message, message
    assert not (tmp_path / "out").exists()  # refused before anything was written


def test_debug_environment_variable_shows_the_traceback(tmp_path):
    out = _run(["-m", "cast_jax.train", "--config=nosuchconfig"], tmp_path, debug=True)
    assert out.returncode != 0
    assert "Traceback" in out.stderr and "ConfigError: unknown config 'nosuchconfig'" in out.stderr
    assert "error: " not in out.stderr


def _raising(error: BaseException) -> Callable[[list[str]], int]:
    def main(argv: list[str]) -> int:
        raise error

    return main


def test_run_returns_mains_exit_code():
    seen = []
    assert cli.run(lambda argv: seen.append(argv) or 3, ["--a=1", cli.DEBUG_FLAG, "b"]) == 3
    assert seen == [["--a=1", "b"]]  # --debug is run's, not main's
    assert cli.run(lambda argv: None, []) == 0
    assert cli.run(lambda argv: {"overall": {}}, []) == 0  # a main that returns its results succeeded


@pytest.mark.parametrize("error", [ConfigError("--config.x: unknown field 'x'"), InputError("bad\n  detail"),
                                   FileNotFoundError("/w: no complete checkpoint"), NotADirectoryError("/f")])
def test_user_errors_are_one_line_and_exit_code_2(error, capsys, monkeypatch):
    monkeypatch.delenv(cli.DEBUG_ENV, raising=False)
    assert cli.run(_raising(error), []) == cli.INPUT_ERROR_EXIT
    captured = capsys.readouterr()
    assert captured.out == "" and captured.err == f"error: {error}\n"


def test_debug_reraises_user_errors(monkeypatch):
    monkeypatch.delenv(cli.DEBUG_ENV, raising=False)
    with pytest.raises(ConfigError):
        cli.run(_raising(ConfigError("x")), [cli.DEBUG_FLAG])
    monkeypatch.setenv(cli.DEBUG_ENV, "1")
    with pytest.raises(ConfigError):
        cli.run(_raising(ConfigError("x")), [])
    monkeypatch.setenv(cli.DEBUG_ENV, "0")
    assert cli.run(_raising(ConfigError("x")), []) == cli.INPUT_ERROR_EXIT


def test_interrupt_exits_130_and_bugs_keep_their_traceback(capsys, monkeypatch):
    monkeypatch.delenv(cli.DEBUG_ENV, raising=False)
    assert cli.run(_raising(KeyboardInterrupt()), []) == cli.INTERRUPTED_EXIT
    assert capsys.readouterr().err == "interrupted\n"
    with pytest.raises(ZeroDivisionError):
        cli.run(_raising(ZeroDivisionError("a bug")), [])
    with pytest.raises(ValueError):  # a plain ValueError is not known to be the user's
        cli.run(_raising(ValueError("a bug")), [])
