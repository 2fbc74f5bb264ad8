#!/usr/bin/env bash
# One task of a `tern compare` sweep as a Slurm array: task K flies shard K/N of the matrix
# and writes OUT_DIR/shard-K.json. Usage (sitl/slurm/submit.sh does this and the merge):
#
#   sbatch --array=0-7 sitl/slurm/compare.sbatch 8 OUT_DIR --scenario A.toml --seeds 100 ...
#
# N is given, not read from the array, so that rerunning one missing task
# (sbatch --array=3 ... 8 OUT_DIR ...) still flies shard 3 of 8. Everything after OUT_DIR is
# passed to `tern compare` as is. TERN names the binary (default: tern on PATH).
#SBATCH --job-name=tern-compare
#SBATCH --cpus-per-task=1
#SBATCH --output=tern-compare-%A_%a.log
set -euo pipefail
n=${1:?usage: compare.sbatch N OUT_DIR [tern compare arguments]}
out=${2:?usage: compare.sbatch N OUT_DIR [tern compare arguments]}
shift 2
k=${SLURM_ARRAY_TASK_ID:?submit as an array job: sbatch --array=0-$((n - 1)) ...}
mkdir -p "$out"
# Written whole or not at all: a task killed midway leaves no half file to merge.
"${TERN:-tern}" compare "$@" --shard "$k/$n" --out "$out/shard-$k.json.part"
mv "$out/shard-$k.json.part" "$out/shard-$k.json"
