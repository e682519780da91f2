#!/usr/bin/env bash
# Run by `launch/tpu.sh prepare` on every TPU VM worker, in the extracted checkout (~/cast_jax): builds
# ~/cast_jax/.venv with exactly the versions of launch/requirements-tpu.lock, then prints one fingerprint line
# that tpu.sh compares across workers.
#
# The default TPU VM images ship Python 3.10 and the project needs >= 3.11: uv (from the package registry,
# pinned) brings a managed CPython 3.11 and installs the lock file into a fresh venv.
#
# CAST_JAX_WORKER_VENV=/path/to/venv: use that existing environment instead (it must already have the
# project's dependencies); nothing is downloaded or installed. (The launcher's tests use it; so can an image
# that was prepared once.)
set -euo pipefail
UV_VERSION=0.13.15
PYTHON_VERSION=3.11
cd "$(dirname "${BASH_SOURCE[0]}")/.."

worker="${TPU_WORKER_ID:-}"
if [ -z "$worker" ]; then  # a TPU VM tells each worker its number through the metadata server
  worker="$(curl -sf -H 'Metadata-Flavor: Google' \
    http://metadata.google.internal/computeMetadata/v1/instance/attributes/agent-worker-number || hostname)"
fi

if [ -n "${CAST_JAX_WORKER_VENV:-}" ]; then
  [ -x "$CAST_JAX_WORKER_VENV/bin/python" ] || { echo "worker $worker: CAST_JAX_WORKER_VENV=$CAST_JAX_WORKER_VENV has no bin/python" >&2; exit 1; }
  rm -rf .venv
  ln -s "$CAST_JAX_WORKER_VENV" .venv
else
  if ! command -v uv >/dev/null && [ ! -x "$HOME/.local/bin/uv" ]; then
    python3 -m pip --version >/dev/null 2>&1 || { sudo apt-get update -q && sudo apt-get install -y -q python3-pip; }
    python3 -m pip install -q --user "uv==$UV_VERSION"
  fi
  UV="$(command -v uv || echo "$HOME/.local/bin/uv")"
  [ -x .venv/bin/python ] || "$UV" venv -q --python "$PYTHON_VERSION" .venv
  "$UV" pip sync -q --python .venv/bin/python launch/requirements-tpu.lock
  "$UV" pip install -q --python .venv/bin/python --no-deps -e .
fi

# What must be the same on every worker: the interpreter, the key packages and everything installed.
.venv/bin/python - "$worker" <<'PY'
import hashlib, importlib.metadata as md, sys
if sys.version_info < (3, 11):
    sys.exit(f"worker {sys.argv[1]}: Python {sys.version.split()[0]} in .venv; cast_jax needs >= 3.11")
dists = sorted(f"{d.metadata['Name'].lower()}=={d.version}" for d in md.distributions() if d.metadata["Name"])
dists = [d for d in dists if not d.startswith("cast_jax==") and not d.startswith("cast-jax==")]
import jax  # the version actually imported (a stray PYTHONPATH shows here)
digest = hashlib.sha256("\n".join(dists).encode()).hexdigest()[:16]
print(f"cast_jax-env worker={sys.argv[1]} python={sys.version.split()[0]} jax={jax.__version__} packages={digest}")
PY
