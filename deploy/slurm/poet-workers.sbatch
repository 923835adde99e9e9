#!/bin/bash
# More workers for a running POET job (poet.sbatch), as a job array: each array task is one
# node running one poet-worker with a rollout process per CPU of its task.
#
#   sbatch --array=1-16 --cpus-per-task=32 deploy/slurm/poet-workers.sbatch
#
# It finds the coordinator in $POET_RUN_DIR (default: the folder sbatch was called from):
# run.sqlite.endpoint (written by poet.sbatch once the coordinator listens) and the secret
# run.sqlite.secret.  POET_TLS_DIR and POET_NAMESPACE as for poet.sbatch.  Cancel the array (scancel) to take
# the workers away again; the run's outcome does not depend on how many there are.  A
# worker refused for good (exit code 3: another version, a ban) ends its array task.
#SBATCH --job-name=poet-workers
#SBATCH --nodes=1
#SBATCH --ntasks=1
#SBATCH --exclusive
set -euo pipefail

run_dir=${POET_RUN_DIR:-${SLURM_SUBMIT_DIR:-$PWD}}
db=$run_dir/run.sqlite
if [[ ! -s $db.endpoint || ! -s $db.secret ]]; then
  echo "poet-workers.sbatch: no running coordinator in $run_dir ($db.endpoint and $db.secret are written by poet.sbatch)" >&2
  exit 2
fi
endpoint=$(<"$db.endpoint")
namespace=(${POET_NAMESPACE:+--namespace "$POET_NAMESPACE"})
tls=()
if [[ -n ${POET_TLS_DIR:-} ]]; then
  tls=(--tls-ca "$POET_TLS_DIR/ca.pem" --tls-cert "$POET_TLS_DIR/worker.pem" --tls-key "$POET_TLS_DIR/worker.key")
fi
exec srun --ntasks=1 --cpus-per-task="${SLURM_CPUS_PER_TASK:-1}" \
  poet-worker --connect "$endpoint" --secret-file "$db.secret" --processes "${SLURM_CPUS_PER_TASK:-1}" "${namespace[@]}" "${tls[@]}"
