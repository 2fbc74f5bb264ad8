#!/usr/bin/env bash
# Submits a `tern compare` sweep to Slurm: an N-task array (compare.sbatch), then its merge
# (merge.sbatch) once every task succeeded. Prints the two job ids.
#
#   sitl/slurm/submit.sh N OUT_DIR [tern compare arguments]
#
# Extra sbatch options (partition, account, time limit) go in SBATCH_OPTS, e.g.
# SBATCH_OPTS="--partition=short --account=lab --time=00:30:00". TERN names the binary.
set -euo pipefail
here=$(cd "$(dirname "$0")" && pwd)
n=${1:?usage: submit.sh N OUT_DIR [tern compare arguments]}
out=${2:?usage: submit.sh N OUT_DIR [tern compare arguments]}
shift 2
mkdir -p "$out"
out=$(cd "$out" && pwd)
# shellcheck disable=SC2086 # SBATCH_OPTS is a list of options
array=$(sbatch --parsable ${SBATCH_OPTS:-} --chdir="$out" --array="0-$((n - 1))" \
  "$here/compare.sbatch" "$n" "$out" "$@")
# shellcheck disable=SC2086
merge=$(sbatch --parsable ${SBATCH_OPTS:-} --chdir="$out" --dependency="afterok:${array%%;*}" \
  "$here/merge.sbatch" "$out" ${TERN_PLOT:+--plot})
echo "array $array merge $merge"
