"""Fixtures shared by every test area, and the session's one persistent XLA compilation cache."""

from __future__ import annotations

import fcntl
import gc
import os
import shutil
import tempfile
from collections.abc import Callable
from pathlib import Path

import jax
import pytest

from cast_jax.tokenizers.training import train_sentencepiece

# Set by the first pytest process of a session; xdist workers and every subprocess a test starts inherit it.
_CACHE_ENV = "CAST_JAX_TEST_XLA_CACHE"
# scripts/test.sh runs the suite in two phases: "parallel" (the xdist workers: every test not marked serial), then
# "serial" (one process: the tests marked serial, multi-process jobs that need the machine's cores to themselves).
# Unset, every selected test runs.
_PHASE_ENV = "CAST_JAX_TEST_PHASE"
# XLA's CPU flags for quick compiles (see pytest_configure).
_FAST_COMPILE = ("--xla_backend_optimization_level=0", "--xla_cpu_use_fusion_emitters=false")

CORPUS = [
    "move to the blue garbage bin",
    "move along the wall on the left",
    "turn left at the end of the hallway",
    "go past the red chair and stop",
    "follow the corridor to the door",
    "put the carrot in the pot",
    "move to the left of the pillar",
] * 20


def pytest_configure(config: pytest.Config) -> None:
    """Every process of the session (both workers, each CLI run a test starts) compiles a given program once:
    the tiny models, train steps and samplers recur across many tests, and compiling them dominates their
    time on a CPU. The cache lives for one session only, so a run never depends on an earlier one."""
    if _CACHE_ENV not in os.environ:
        os.environ[_CACHE_ENV] = tempfile.mkdtemp(prefix="cast_jax_xla_cache_")
        config.add_cleanup(lambda: shutil.rmtree(os.environ.pop(_CACHE_ENV), ignore_errors=True))
    os.environ["JAX_COMPILATION_CACHE_DIR"] = os.environ[_CACHE_ENV]
    os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "0"
    jax.config.update("jax_compilation_cache_dir", os.environ[_CACHE_ENV])
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    # The tests' programs are small and run a few steps each, so compiling them is most of their time. Two parts
    # of XLA's CPU compile are slow and need not run here: LLVM's optimization of the generated code, and the
    # MLIR fusion emitters (the older emitters compile the same fusions several times faster). The tiny atomic
    # policy's gradient: 38.8 s to compile, 16 ms a step with XLA's defaults; 6.0 s and 50 ms with these. Set
    # before any backend starts; workers and subprocesses inherit it. Benchmarks and users' runs keep the defaults.
    # CAST_JAX_TEST_XLA_DEFAULTS=1 runs the tests as users' runs compile.
    if os.environ.get("CAST_JAX_TEST_XLA_DEFAULTS") != "1":
        flags = os.environ.get("XLA_FLAGS", "").split()
        os.environ["XLA_FLAGS"] = " ".join([*flags, *(f for f in _FAST_COMPILE if f not in flags)])
    # A worker's heap grows to ~10M objects (traced and compiled programs, TensorFlow's graphs), and with the
    # default thresholds every full collection walks all of it: 160 s of a 422 s atomic training test went to 22
    # of them. Collecting less often leaves the same garbage, collected later (that test: 422 s -> 312 s).
    gc.set_threshold(50_000, 20, 10)


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Only this phase's tests (`_PHASE_ENV`); modules holding end-to-end (slow) tests run first, each kept whole
    (its module fixtures are made once): the last tests the xdist workers take are then short ones, and the two
    workers finish together instead of one running a minutes-long test alone at the end."""
    phase = os.environ.get(_PHASE_ENV)
    if phase is not None:
        if phase not in ("parallel", "serial"):
            raise pytest.UsageError(f"{_PHASE_ENV}={phase!r}: expected 'parallel' or 'serial' (or unset)")
        keep = [item for item in items if (item.get_closest_marker("serial") is not None) == (phase == "serial")]
        config.hook.pytest_deselected(items=[item for item in items if item not in keep])
        items[:] = keep
    slow = {item.path for item in items if item.get_closest_marker("slow")}
    items.sort(key=lambda item: item.path not in slow)  # stable: collection order within each part


@pytest.fixture(scope="session")
def atomic_run(tmp_path_factory) -> str:
    """The workdir of the tiny atomic policy of tests/atomic trained for one step, made once per session (by the
    first xdist worker to ask for it) for every test that draws from a trained atomic policy (read it, do not
    write into it)."""
    from tests.atomic.conftest import train_tiny_run

    return _made_once(_session_folder(tmp_path_factory) / "atomic_run", train_tiny_run)


def _session_folder(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The session's temporary folder, which an xdist worker's own (`popen-gw<N>`) sits in."""
    base = tmp_path_factory.getbasetemp()
    return base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base


def _made_once(folder: Path, make: Callable[[Path], str]) -> str:
    """`make(folder)`'s result, made by the first process of the session to ask; the others wait on a file lock
    meanwhile, then read it (each worker would otherwise train its own copy: 35-50 s of CPU on two cores)."""
    done = folder.with_name(folder.name + ".done")
    with open(folder.with_name(folder.name + ".lock"), "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # released when the file closes, or when a worker dies holding it
        if not done.is_file():
            shutil.rmtree(folder, ignore_errors=True)  # what a worker that died while making it left
            folder.mkdir(parents=True)
            done.write_text(make(folder))
        return done.read_text()


@pytest.fixture(scope="session")
def spm_model_path(tmp_path_factory) -> str:
    """A tiny sentencepiece model with PaliGemma's special ids, trained on the spot."""
    return str(train_sentencepiece(CORPUS, tmp_path_factory.mktemp("spm") / "tiny.model", vocab_size=300))
