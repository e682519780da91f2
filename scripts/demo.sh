#!/usr/bin/env bash
# Set-up command 1: install and run the main job on the embedded default.
source "$(dirname "$0")/env.sh" ""  # no extras (and keep this script's own arguments out of env.sh)
python -m cast_jax.demo "$@"
