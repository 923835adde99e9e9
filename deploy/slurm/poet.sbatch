#!/bin/bash
# A POET run as one Slurm job (README, Running on a cluster): the coordinator on the job's
# first node, one poet-worker per other node with a rollout process per CPU of its task.
#
#   sbatch --nodes=9 --cpus-per-task=32 deploy/slurm/poet.sbatch [poet-coordinator FLAGS...]
#
# The run lives in $POET_RUN_DIR (default: the folder sbatch was called from), which every
# node must see (a shared file system): run.sqlite, its secret run.sqlite.secret (mode 600,
# made by a new run) and run.sqlite.endpoint (where the coordinator listens, for
# poet-workers.sbatch).  Submitting the same script again resumes the run.  Environment:
#   POET_PORT (7447), POET_LISTEN_HOST (0.0.0.0: every interface of the first node),
#   POET_NAMESPACE (the run's key prefix, for both sides; default poet/default),
#   POET_TLS_DIR (TLS on, mutual: ca.pem, coordinator.pem/.key, worker.pem/.key in it),
#   POET_CACHE_DIR (the noise table's cache; default ~/.cache/poet on each node).
#SBATCH --job-name=poet
#SBATCH --nodes=2
#SBATCH --ntasks-per-node=1
#SBATCH --exclusive
set -euo pipefail

run_dir=${POET_RUN_DIR:-${SLURM_SUBMIT_DIR:-$PWD}}
db=$run_dir/run.sqlite
port=${POET_PORT:-7447}
mapfile -t nodes < <(scontrol show hostnames "$SLURM_JOB_NODELIST")
head=${nodes[0]}
scheme=tcp
coordinator_tls=() worker_tls=()
if [[ -n ${POET_TLS_DIR:-} ]]; then
  scheme=tls
  coordinator_tls=(--tls-cert "$POET_TLS_DIR/coordinator.pem" --tls-key "$POET_TLS_DIR/coordinator.key"
    --tls-ca "$POET_TLS_DIR/ca.pem")
  worker_tls=(--tls-ca "$POET_TLS_DIR/ca.pem" --tls-cert "$POET_TLS_DIR/worker.pem"
    --tls-key "$POET_TLS_DIR/worker.key")
fi
namespace=(${POET_NAMESPACE:+--namespace "$POET_NAMESPACE"})
cpus=${SLURM_CPUS_PER_TASK:-1}
endpoint=$scheme/$head:$port

# The coordinator, with local workers on the rest of its node's CPUs.
srun --nodes=1 --ntasks=1 --nodelist="$head" --cpus-per-task="$cpus" \
  poet-coordinator --db "$db" --listen "$scheme/${POET_LISTEN_HOST:-0.0.0.0}:$port" \
  --local-workers "$((cpus > 1 ? cpus - 1 : 1))" "${namespace[@]}" "${coordinator_tls[@]}" "$@" &
coordinator=$!

# A new run writes its secret once it listens: wait for it (or for the coordinator's end).
while [[ ! -s $db.secret ]]; do
  if ! kill -0 "$coordinator" 2>/dev/null; then
    wait "$coordinator"
    exit $?
  fi
  sleep 1
done
echo "$endpoint" > "$db.endpoint"

workers=
if ((${#nodes[@]} > 1)); then
  srun --nodes="$((${#nodes[@]} - 1))" --ntasks-per-node=1 --exclude="$head" --cpus-per-task="$cpus" \
    poet-worker --connect "$endpoint" --secret-file "$db.secret" --processes "$cpus" "${namespace[@]}" "${worker_tls[@]}" &
  workers=$!
fi

# The run ends when its coordinator does (--iterations, a signal, an error); its workers
# are stopped then.
status=0
wait "$coordinator" || status=$?
if [[ -n $workers ]]; then
  kill -TERM "$workers" 2>/dev/null || true
  wait "$workers" || true
fi
rm -f "$db.endpoint"
exit "$status"
