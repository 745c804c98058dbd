#!/bin/bash
# Slurm array of physim factory workers: 16 tasks, one worker process each, all claiming jobs
# from one coordinator. Each task exits when the run is done; more workers: a larger --array.
#
#   sbatch deploy/slurm/physim-workers.sbatch
#   COORDINATOR=tls/coord.cluster:7447 SECURE_DIR=/shared/physim/secure sbatch --array=0-63 deploy/slurm/physim-workers.sbatch
#
# COORDINATOR: the coordinator's zenoh endpoint (`factory coordinator --secure DIR --listen tls/0.0.0.0:7447`).
# SECURE_DIR:  the `factory certs` folder, at the same path on every node (a shared file system):
#              the client configs name ca.crt by the absolute path the folder had when made.
#              Workers need only clients/worker.json5 and ca.crt; keep ca.key elsewhere.
# PHYSIM_VENV: a virtual environment with the factory installed (on the shared file system);
#              without it, `factory` must be on PATH.
#SBATCH --job-name=physim-workers
#SBATCH --array=0-15
#SBATCH --ntasks=1
#SBATCH --cpus-per-task=2
#SBATCH --mem=4G
#SBATCH --time=08:00:00
#SBATCH --output=physim-workers-%A_%a.out
# SIGTERM a minute before the time limit: the worker finishes its current job and exits.
#SBATCH --signal=B:TERM@60
set -euo pipefail

COORDINATOR="${COORDINATOR:-tls/coordinator.example:7447}"
SECURE_DIR="${SECURE_DIR:-$HOME/physim/secure}"
ZENOH_CONFIG="${ZENOH_CONFIG:-$SECURE_DIR/clients/worker.json5}"
KINDS="${KINDS:-simulate,render}"
if [[ -n "${PHYSIM_VENV:-}" ]]; then export PATH="$PHYSIM_VENV/bin:$PATH"; fi
# the asset cache on node-local disk
export PHYSIM_CACHE="${PHYSIM_CACHE:-${TMPDIR:-/tmp}/physim-cache-$(id -un)}"

if [[ ! -r "$ZENOH_CONFIG" ]]; then
  echo "physim-workers: no client config $ZENOH_CONFIG (make SECURE_DIR with: factory certs \$SECURE_DIR --host COORDINATOR_HOST)" >&2
  exit 2
fi

# exec: Slurm's SIGTERM reaches the worker itself, which finishes its current job and exits (one
# process: a `-n N` parent does not pass SIGTERM on to its N processes)
exec factory worker \
  --connect "$COORDINATOR" \
  --zenoh-config "$ZENOH_CONFIG" \
  --kinds "$KINDS" \
  -n 1 \
  --id "physim-$SLURM_ARRAY_JOB_ID-$SLURM_ARRAY_TASK_ID" \
  --exit-when-done
