#!/usr/bin/env bash
# TPU VMs and pods with gcloud: create, prepare, run the same command on every worker, ssh, logs, delete.
#
#   launch/tpu.sh create  NAME [--type=v4-16] [--version=tpu-ubuntu2204-base] [--spot]
#   launch/tpu.sh prepare NAME              copy this checkout (tracked files) to every worker and build its
#                                           environment (Python 3.11 + launch/requirements-tpu.lock, via uv)
#   launch/tpu.sh run     NAME [--wait] -- COMMAND...
#                                           start COMMAND in ~/cast_jax on every worker at once, detached
#                                           (survives a dropped ssh); --wait streams worker 0 and exits with
#                                           worker 0's exit code
#   launch/tpu.sh logs    NAME              copy every worker's logs to launch/logs/NAME/worker-<i>/
#   launch/tpu.sh ssh     NAME [WORKER]     interactive shell (default worker 0)
#   launch/tpu.sh stop    NAME              SIGTERM the job on every worker (the trainer saves, then exits)
#   launch/tpu.sh delete  NAME
#
# Environment: TPU_ZONE (required), TPU_PROJECT (default: gcloud's), CAST_JAX_WORKER_VENV (prepare: use this
# existing environment on the workers instead of building one; see launch/worker_env.sh), TPU_LOGS_DIR
# (where `logs` copies to; default launch/logs). Example for a
# v4-16 (2 hosts, 8 chips; the nav config's mesh is data -1 x fsdp 8): see README.md, "Pods".
#
# Preemption (spot VMs, `stop`): the trainer saves on SIGTERM, every worker the same step; recreate the VM,
# `prepare`, and `run` the same command: it resumes from the latest complete checkpoint in the workdir.
set -euo pipefail

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
GCLOUD=(gcloud compute tpus tpu-vm)
REMOTE_DIR='~/cast_jax'
LOG_DIR='~/cast_jax_logs'
LOGS="${TPU_LOGS_DIR:-$ROOT/launch/logs}"

usage() { sed -n '2,16p' "$0" | sed 's/^# \{0,1\}//'; exit 2; }
[ $# -ge 2 ] || usage
cmd="$1" name="$2"; shift 2
: "${TPU_ZONE:?set TPU_ZONE (e.g. us-central2-b)}"
COMMON=(--zone="$TPU_ZONE")
[ -n "${TPU_PROJECT:-}" ] && COMMON+=(--project="$TPU_PROJECT")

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
    "${GCLOUD[@]}" create "$name" "${COMMON[@]}" --accelerator-type="$type" --version="$version" ${extra[@]+"${extra[@]}"}
    ;;
  prepare)
    tmp="$(mktemp -d)"
    trap 'rm -rf "$tmp"' EXIT
    git -C "$ROOT" ls-files -z | tar -C "$ROOT" --null -T - -czf "$tmp/cast_jax.tar.gz"
    "${GCLOUD[@]}" scp "$tmp/cast_jax.tar.gz" "$name":cast_jax.tar.gz "${COMMON[@]}" --worker=all
    venv=""
    [ -n "${CAST_JAX_WORKER_VENV:-}" ] && venv="CAST_JAX_WORKER_VENV=$(printf '%q' "$CAST_JAX_WORKER_VENV") "
    # A fresh copy of the checkout (files deleted here disappear there too); the venv is kept between prepares.
    "${GCLOUD[@]}" ssh "$name" "${COMMON[@]}" --worker=all --command="set -e; mkdir -p $REMOTE_DIR $LOG_DIR; \
      find $REMOTE_DIR -mindepth 1 -maxdepth 1 ! -name .venv -exec rm -rf {} +; \
      tar -xzf cast_jax.tar.gz -C $REMOTE_DIR; ${venv}bash $REMOTE_DIR/launch/worker_env.sh" | tee "$tmp/prepare.out"
    # Every worker must run the same versions: the pod's processes would otherwise disagree in ways that
    # show up far from the cause (a different jax on one host, a stray PYTHONPATH).
    # The workers print at once into one stream, so a record may run on from another's: take the records, not lines.
    prints="$(grep -oE 'cast_jax-env worker=[0-9]+ python=[^ ]+ jax=[^ ]+ packages=[0-9a-f]{16}' "$tmp/prepare.out" \
      | sort -u || true)"
    workers="$("${GCLOUD[@]}" describe "$name" "${COMMON[@]}" --format='value(networkEndpoints.len())')"
    [ "$(printf '%s\n' "$prints" | grep -c . || true)" = "$workers" ] || {
      echo "error: prepare: expected an environment line from each of the $workers workers, got:" >&2
      echo "$prints" >&2; exit 1; }
    reference="$(printf '%s\n' "$prints" | grep ' worker=0 ' | cut -d' ' -f3- || true)"
    while read -r line; do
      if [ "$(echo "$line" | cut -d' ' -f3-)" != "$reference" ]; then
        echo "error: prepare: $(echo "$line" | cut -d' ' -f2)'s environment differs from worker=0's:" >&2
        echo "  worker=0: $reference" >&2
        echo "  $(echo "$line" | cut -d' ' -f2-)" >&2
        exit 1
      fi
    done <<< "$prints"
    echo "prepared $workers worker(s) of $name: $reference"
    ;;
  run)
    wait=0
    while [ $# -gt 0 ] && [ "$1" != "--" ]; do
      case "$1" in --wait) wait=1 ;; *) echo "unknown option $1 (the command goes after --)" >&2; exit 2 ;; esac
      shift
    done
    [ "${1:-}" = "--" ] || usage
    shift
    [ $# -gt 0 ] || usage
    job="$(printf '%q ' "$@")"
    stamp="$(date +%Y%m%d-%H%M%S)-$$"
    log="$LOG_DIR/$stamp.log"
    # The same command on every worker at once: JAX forms the pod from them. The job's pid (what `stop`
    # signals) and, once it ends, its exit code are left beside the logs.
    inner="cd $REMOTE_DIR && export PATH=$REMOTE_DIR/.venv/bin:\$PATH && { $job & echo \$! > $LOG_DIR/job.pid; \
      wait \$!; echo \$? > $LOG_DIR/job.rc; }"
    # Only nohup goes to the background (`a && b &` would background the list, and its shell would hold the
    # ssh session's output open until the job ends).
    "${GCLOUD[@]}" ssh "$name" "${COMMON[@]}" --worker=all --command="mkdir -p $LOG_DIR && \
      rm -f $LOG_DIR/job.pid $LOG_DIR/job.rc || exit 1; nohup bash -c $(printf '%q' "$inner") > $log 2>&1 < /dev/null &"
    echo "started on every worker of $name; logs: $log (launch/tpu.sh logs $name)"
    if [ "$wait" = 1 ]; then
      "${GCLOUD[@]}" ssh "$name" "${COMMON[@]}" --worker=0 --command="while [ ! -s $LOG_DIR/job.pid ]; do sleep 0.2; \
        done; tail -n +1 --pid=\$(cat $LOG_DIR/job.pid) -f $log; while [ ! -s $LOG_DIR/job.rc ]; do sleep 0.2; done; \
        exit \$(cat $LOG_DIR/job.rc)"
    fi
    ;;
  logs)
    workers="$("${GCLOUD[@]}" describe "$name" "${COMMON[@]}" --format='value(networkEndpoints.len())')"
    for ((i = 0; i < workers; i++)); do
      mkdir -p "$LOGS/$name/worker-$i"
      "${GCLOUD[@]}" scp --recurse "$name:$LOG_DIR/*" "$LOGS/$name/worker-$i/" "${COMMON[@]}" --worker="$i"
    done
    echo "logs in $LOGS/$name/"
    ;;
  ssh)
    "${GCLOUD[@]}" ssh "$name" "${COMMON[@]}" --worker="${1:-0}"
    ;;
  stop)
    "${GCLOUD[@]}" ssh "$name" "${COMMON[@]}" --worker=all --command="[ -s $LOG_DIR/job.pid ] && \
      kill -TERM \$(cat $LOG_DIR/job.pid) 2>/dev/null; true"
    ;;
  delete)
    "${GCLOUD[@]}" delete "$name" "${COMMON[@]}" --quiet
    ;;
  *) usage ;;
esac
