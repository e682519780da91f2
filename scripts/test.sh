#!/usr/bin/env bash
# Set-up command 2: install with the test extras and run the whole suite (slow end-to-end tests included).
source "$(dirname "$0")/env.sh" dev,parity,vlm
ruff check .
python -m pytest -n 2 "$@"
