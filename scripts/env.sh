# Sourced by the set-up scripts: creates .venv (once) and installs cast_jax with the given extras.
# Usage: source scripts/env.sh [EXTRAS]   e.g. `source scripts/env.sh dev,parity`
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
VENV="${CAST_JAX_VENV:-$ROOT/.venv}"
PY="${PYTHON:-python3}"
if [ ! -x "$VENV/bin/python" ]; then
  echo "[setup] creating virtual environment in $VENV"
  "$PY" -m venv "$VENV"
  "$VENV/bin/pip" install -q --upgrade pip
fi
SPEC="$ROOT"
[ -n "${1:-}" ] && SPEC="$ROOT[$1]"
echo "[setup] installing cast_jax${1:+[$1]} (first time: a few minutes)"
"$VENV/bin/pip" install -q -e "$SPEC"
export PATH="$VENV/bin:$PATH"
cd "$ROOT"
