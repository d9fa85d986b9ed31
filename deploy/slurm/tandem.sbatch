#!/bin/bash
# Tandem on a Slurm allocation: the coordinator on the first node, one
# worker per node (the first node included), the store on a shared
# filesystem.
#
#   cargo build --release -p tandem-cli -p tandem-worker
#   sbatch deploy/slurm/tandem.sbatch                      # from the repo root
#   sbatch --nodes=8 --export=ALL,TANDEM_PRESET=quick,TANDEM_JOB=quick deploy/slurm/tandem.sbatch
#
# Settings (environment, all optional):
#   TANDEM_BIN_DIR   where `tandem` and `tandem-worker` are
#                    (default: $SLURM_SUBMIT_DIR/target/release)
#   TANDEM_PRESET    quick | paper (default paper)
#   TANDEM_CONFIG    a TOML config instead of the preset
#   TANDEM_JOB       job name in the store (default: the preset's name)
#   TANDEM_STORE_DIR shared directory for the store
#                    (default: $SCRATCH/tandem-store)
#   TANDEM_PORT      coordinator port (default 7070)
#
# Resubmitting the same script continues the job: the coordinator runs with
# --resume-if-exists and every committed step is in the store. So a job cut
# off by the time limit loses at most the tasks in flight.
#
#SBATCH --job-name=tandem
#SBATCH --nodes=4
#SBATCH --ntasks-per-node=1
#SBATCH --cpus-per-task=16
#SBATCH --time=12:00:00
#SBATCH --output=tandem-%j.out

set -euo pipefail

bin_dir=${TANDEM_BIN_DIR:-${SLURM_SUBMIT_DIR:-$PWD}/target/release}
preset=${TANDEM_PRESET:-paper}
job=${TANDEM_JOB:-$preset}
port=${TANDEM_PORT:-7070}
store_dir=${TANDEM_STORE_DIR:-${SCRATCH:?set SCRATCH or TANDEM_STORE_DIR to a directory every node sees}/tandem-store}
threads=${SLURM_CPUS_PER_TASK:?run with --cpus-per-task}

for b in tandem tandem-worker; do
  [[ -x "$bin_dir/$b" ]] || { echo "tandem.sbatch: no $bin_dir/$b (set TANDEM_BIN_DIR)" >&2; exit 1; }
done
mkdir -p "$store_dir"

if [[ -n "${TANDEM_CONFIG:-}" ]]; then
  inputs=(--config "$TANDEM_CONFIG")
else
  inputs=(--preset "$preset")
fi

# A fresh shared secret per allocation; srun passes the environment on
# (--export=ALL is the default), so every step sees it. Never printed.
TANDEM_TOKEN=$(head -c 32 /dev/urandom | od -An -tx1 | tr -d ' \n')
export TANDEM_TOKEN

first=$(scontrol show hostnames "$SLURM_JOB_NODELIST" | head -n 1)
coordinator_url="http://$first:$port"

# --overlap on both steps: the coordinator (light) shares the first node's
# CPUs with that node's worker instead of blocking it.
srun --nodes=1 --ntasks=1 --cpus-per-task=1 --overlap -w "$first" \
  "$bin_dir/tandem" train "${inputs[@]}" --job "$job" \
  --store "file://$store_dir" --workers 0 --listen "0.0.0.0:$port" \
  --resume-if-exists --log-json &
coordinator_pid=$!

# Wait until the coordinator accepts connections (it builds the job's
# inputs first), or give up if it exits.
# shellcheck disable=SC2016 # $0 and $1 are the inner shell's arguments
until timeout 5 bash -c 'exec 3<>"/dev/tcp/$0/$1"' "$first" "$port" 2>/dev/null; do
  if ! kill -0 "$coordinator_pid" 2>/dev/null; then
    wait "$coordinator_pid" && status=0 || status=$?
    echo "tandem.sbatch: coordinator exited ($status) before listening" >&2
    exit "$status"
  fi
  sleep 2
done

srun --nodes="$SLURM_JOB_NUM_NODES" --ntasks-per-node=1 \
  --cpus-per-task="$threads" --overlap \
  "$bin_dir/tandem-worker" --coordinator "$coordinator_url" \
  --threads "$threads" --log-json &
workers_pid=$!

# The job's status is the coordinator's. Workers exit 0 by themselves when
# the job is complete; if the coordinator failed, stop them (SIGTERM: they
# hand back their leases).
wait "$coordinator_pid" && status=0 || status=$?
if [[ $status -ne 0 ]]; then
  kill -TERM "$workers_pid" 2>/dev/null || true
fi
# Give the workers two minutes to notice, then stop the step (srun forwards
# SIGTERM to its tasks).
for _ in $(seq 60); do
  kill -0 "$workers_pid" 2>/dev/null || break
  sleep 2
done
kill -TERM "$workers_pid" 2>/dev/null || true
wait "$workers_pid" || true
echo "tandem.sbatch: coordinator exited with status $status"
exit "$status"
