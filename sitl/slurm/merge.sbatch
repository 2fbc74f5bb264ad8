#!/usr/bin/env bash
# The merge of a `tern compare` sweep (sitl/slurm/compare.sbatch): joins OUT_DIR/shard-*.json
# into OUT_DIR/table.md, table.csv and figures/. Exits non-zero, naming the missing shards and
# flights, if any task's file is absent; rerun those tasks, then this. Usage:
#
#   sbatch --dependency=afterok:ARRAY_JOB_ID sitl/slurm/merge.sbatch OUT_DIR [--plot]
#SBATCH --job-name=tern-merge
#SBATCH --cpus-per-task=1
#SBATCH --output=tern-merge-%j.log
set -euo pipefail
out=${1:?usage: merge.sbatch OUT_DIR [--plot]}
plot=()
if [ "${2:-}" = "--plot" ]; then plot=(--plot "$out/figures"); fi
"${TERN:-tern}" compare merge "$out"/shard-*.json --md "$out/table.md" --csv "$out/table.csv" \
  "${plot[@]}" > /dev/null
echo "merged into $out/table.md"
