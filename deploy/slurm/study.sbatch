#!/usr/bin/env bash
# A study as a SLURM array job: task I of an array of N runs `fpv study --shard` (I/N from
# SLURM_ARRAY_TASK_ID / SLURM_ARRAY_TASK_COUNT), i.e. cells I, I+N, I+2N, ... of the plan, into one
# output folder on a shared file system. Demos are collected once: each task is taken by the first
# shard that needs it (a lock file in OUT/data), the others wait for it. Interrupted or requeued
# tasks resume from their cells' checkpoints. Afterwards merge the shards' JSON into the tables:
#
#   export PLAN=studies/fusion.toml OUT=$PWD/runs/fusion      # OUT on a file system every node sees
#   jid=$(sbatch --parsable --array=0-9 deploy/slurm/study.sbatch)
#   sbatch --dependency=afterok:$jid --wrap "fpv study --plan $PLAN --out $OUT --merge"
#
# Optional: collect first in its own array (tasks shared out by --shard), so that no cell waits:
#   cid=$(sbatch --parsable --array=0-7 --export=ALL,STAGE=collect deploy/slurm/study.sbatch)
#   jid=$(sbatch --parsable --dependency=afterok:$cid --array=0-9 deploy/slurm/study.sbatch)
#
# Use a contiguous --array=0-(N-1) (a step or gaps would leave cells unrun; fpv refuses them).
# Set FPV=/path/to/fpv if it is not on PATH, EXTRA="--paper-scale" for the paper's sizes and
# DEVICE=gpu with --gres=gpu:1 on GPU nodes.
#SBATCH --job-name=fpv-study
#SBATCH --cpus-per-task=2
#SBATCH --output=fpv-study-%A_%a.out
#SBATCH --requeue
set -euo pipefail
: "${PLAN:?set PLAN to the plan file (studies/<name>.toml)}"
: "${OUT:?set OUT to the shared output folder}"
FPV=${FPV:-fpv}
DEVICE=${DEVICE:-auto}
STAGE=${STAGE:-cells}
echo "fpv study: array task ${SLURM_ARRAY_TASK_ID:-?} of ${SLURM_ARRAY_TASK_COUNT:-?} on $(hostname), stage $STAGE"
if [ "$STAGE" = collect ]; then
  exec "$FPV" study --plan "$PLAN" --out "$OUT" --shard --collect-only ${EXTRA:-}
fi
exec "$FPV" study --plan "$PLAN" --out "$OUT" --shard --device "$DEVICE" ${EXTRA:-}
