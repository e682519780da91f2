#!/usr/bin/env bash
# TPU VMs and pods with gcloud: create, prepare, run the same command on every worker, ssh, logs, delete.
#
#   launch/tpu.sh create  NAME [--type=v4-16] [--version=tpu-ubuntu2204-base] [--spot]
#   launch/tpu.sh prepare NAME              copy this checkout (tracked files) to every worker and install it
#   launch/tpu.sh run     NAME [--wait] -- COMMAND...
#                                           start COMMAND in ~/cast_jax on every worker at once, detached
#                                           (survives a dropped ssh); --wait streams worker 0 and waits
#   launch/tpu.sh logs    NAME              copy every worker's logs to launch/logs/NAME/worker-<i>/
#   launch/tpu.sh ssh     NAME [WORKER]     interactive shell (default worker 0)
#   launch/tpu.sh stop    NAME              kill the running job on every worker
#   launch/tpu.sh delete  NAME
#
# Zone and project: TPU_ZONE (required), TPU_PROJECT (default: gcloud's). Example for a v4-16 (2 hosts,
# 8 chips; the nav config's mesh is data -1 x fsdp 8):
#
#   export TPU_ZONE=us-central2-b
#   launch/tpu.sh create cast-v4 --type=v4-16
#   launch/tpu.sh prepare cast-v4
#   launch/tpu.sh run cast-v4 -- python -m cast_jax.train --config=nav --distributed \
#       --config.workdir=gs://BUCKET/runs/nav --config.init_from=gs://BUCKET/paligemma-3b-pt-224.npz \
#       --config.tokenizer.path=/path/on/workers/paligemma_tokenizer.model --config.data.data_dir=gs://BUCKET/tfds
#   launch/tpu.sh logs cast-v4
#
# Preemption (spot VMs): the trainer saves on SIGTERM; recreate the VM, `prepare`, and `run` the same
# command: it resumes from the latest complete checkpoint in the workdir.
set -euo pipefail

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
: "${TPU_ZONE:?set TPU_ZONE (e.g. us-central2-b)}"
GCLOUD=(gcloud compute tpus tpu-vm)
COMMON=(--zone="$TPU_ZONE")
[ -n "${TPU_PROJECT:-}" ] && COMMON+=(--project="$TPU_PROJECT")
REMOTE_DIR='~/cast_jax'
LOG_DIR='~/cast_jax_logs'

usage() { sed -n '2,14p' "$0" | sed 's/^# \{0,1\}//'; exit 2; }
[ $# -ge 2 ] || usage
cmd="$1" name="$2"; shift 2

case "$cmd" in
  create)
    type=v4-16 version=tpu-ubuntu2204-base extra=()
    for a in "$@"; do
      case "$a" in
        --type=*) type="${a#*=}" ;;
        --version=*) version="${a#*=}" ;;
        --spot) extra+=(--spot) ;;
        *) echo "unknown option $a" >&2; exit 2 ;;
      esac
    done
    "${GCLOUD[@]}" create "$name" "${COMMON[@]}" --accelerator-type="$type" --version="$version" "${extra[@]}"
    ;;
  prepare)
    archive="$(mktemp -d)/cast_jax.tar.gz"
    git -C "$ROOT" ls-files -z | tar -C "$ROOT" --null -T - -czf "$archive"
    "${GCLOUD[@]}" scp "$archive" "$name":cast_jax.tar.gz "${COMMON[@]}" --worker=all
    "${GCLOUD[@]}" ssh "$name" "${COMMON[@]}" --worker=all --command="set -e; mkdir -p $REMOTE_DIR $LOG_DIR; \
      tar -xzf cast_jax.tar.gz -C $REMOTE_DIR; cd $REMOTE_DIR; source scripts/env.sh; pip install -q -U 'jax[tpu]'"
    ;;
  run)
    wait=0
    while [ $# -gt 0 ] && [ "$1" != "--" ]; do
      case "$1" in --wait) wait=1 ;; *) echo "unknown option $1 (the command goes after --)" >&2; exit 2 ;; esac
      shift
    done
    [ "${1:-}" = "--" ] || usage
    shift
    job="$(printf '%q ' "$@")"
    stamp="$(date +%Y%m%d-%H%M%S)"
    log="$LOG_DIR/$stamp.log"
    # The same command on every worker at once: JAX's TPU runtime forms the pod from them.
    "${GCLOUD[@]}" ssh "$name" "${COMMON[@]}" --worker=all --command="cd $REMOTE_DIR && mkdir -p $LOG_DIR && \
      PATH=$REMOTE_DIR/.venv/bin:\$PATH nohup $job > $log 2>&1 < /dev/null & echo \$! > $LOG_DIR/job.pid"
    echo "started on every worker of $name; logs: $log (launch/tpu.sh logs $name)"
    if [ "$wait" = 1 ]; then
      "${GCLOUD[@]}" ssh "$name" "${COMMON[@]}" --worker=0 --command="tail -n +1 --pid=\$(cat $LOG_DIR/job.pid) -f $log"
    fi
    ;;
  logs)
    workers="$("${GCLOUD[@]}" describe "$name" "${COMMON[@]}" --format='value(networkEndpoints.len())')"
    for ((i = 0; i < workers; i++)); do
      mkdir -p "$ROOT/launch/logs/$name/worker-$i"
      "${GCLOUD[@]}" scp --recurse "$name:$LOG_DIR/*" "$ROOT/launch/logs/$name/worker-$i/" "${COMMON[@]}" --worker="$i"
    done
    echo "logs in launch/logs/$name/"
    ;;
  ssh)
    "${GCLOUD[@]}" ssh "$name" "${COMMON[@]}" --worker="${1:-0}"
    ;;
  stop)
    "${GCLOUD[@]}" ssh "$name" "${COMMON[@]}" --worker=all --command="kill \$(cat $LOG_DIR/job.pid) || true"
    ;;
  delete)
    "${GCLOUD[@]}" delete "$name" "${COMMON[@]}" --quiet
    ;;
  *) usage ;;
esac
