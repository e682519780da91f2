"""Transparent huge pages for the process's large allocations (glibc's `glibc.malloc.hugetlb` tunable).

XLA on CPU allocates every output and temporary buffer of a step afresh, and glibc serves allocations above
32 MB with a new mmap each time, so every step first-touches its gigabytes of buffers page by page: on the
`bench` PaliGemma the kernel's page faults were a third of the training step (7.8 s -> 4.9 s with this
tunable, benchmarks/bench_paligemma.py). With ``glibc.malloc.hugetlb=1`` glibc asks for transparent huge
pages on those mappings (512x fewer faults) when the kernel's THP mode is ``madvise`` or ``always``.

glibc reads tunables only at process start, so `reexec_if_needed` restarts the process once with the tunable
added to ``GLIBC_TUNABLES`` (keeping any the user set). It does nothing off Linux, on glibc < 2.35, when THP
is off, when the tunable is already there, or with ``CAST_JAX_HUGEPAGES=0``.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Mapping
from pathlib import Path

TUNABLE = "glibc.malloc.hugetlb=1"
TUNABLES_ENV = "GLIBC_TUNABLES"
OPT_OUT_ENV = "CAST_JAX_HUGEPAGES"  # "0" keeps the process as started
THP_MODE = Path("/sys/kernel/mm/transparent_hugepage/enabled")


def glibc_version() -> tuple[int, int] | None:
    """(major, minor) of the C library, or None if it is not glibc."""
    try:
        name, version = os.confstr("CS_GNU_LIBC_VERSION").split()  # "glibc 2.36"
    except (AttributeError, ValueError, OSError):
        return None
    major, minor = version.split(".")[:2]
    return (int(major), int(minor)) if name == "glibc" else None


def thp_available(mode_file: Path = THP_MODE) -> bool:
    """Whether the kernel grants transparent huge pages to a mapping that asks (mode madvise or always)."""
    try:
        text = mode_file.read_text()
    except OSError:
        return False
    return "[never]" not in text


def environment_with_tunable(env: Mapping[str, str]) -> dict[str, str] | None:
    """`env` with the tunable appended to GLIBC_TUNABLES, or None if it holds it already or opts out."""
    if env.get(OPT_OUT_ENV, "").strip() == "0":
        return None
    current = env.get(TUNABLES_ENV, "")
    if "glibc.malloc.hugetlb=" in current:
        return None
    return {**env, TUNABLES_ENV: f"{current}:{TUNABLE}" if current else TUNABLE}


def reexec_if_needed() -> None:
    """Restarts this Python process (same interpreter, arguments, pid) with the tunable, if it helps here."""
    if not sys.platform.startswith("linux") or (glibc_version() or (0, 0)) < (2, 35) or not thp_available():
        return
    env = environment_with_tunable(os.environ)
    if env is None:
        return
    sys.stdout.flush()
    sys.stderr.flush()
    os.execve(sys.executable, [sys.executable, *sys.orig_argv[1:]], env)
