#!/usr/bin/env bash
# Regenerates launch/requirements-tpu.lock, the exact versions every TPU VM worker installs (`tpu.sh prepare`),
# from pyproject.toml's dependencies plus the `tpu` extra (jax[tpu], hence libtpu). Run it after changing
# pyproject.toml's dependencies, and commit the lock file. Needs uv (`pip install uv`).
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
uv pip compile pyproject.toml --extra tpu --python-version 3.11 --python-platform x86_64-manylinux_2_35 \
  --custom-compile-command "launch/lock.sh" -o launch/requirements-tpu.lock "$@"
