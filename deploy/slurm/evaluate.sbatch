#!/bin/bash
# powerbev evaluate on nuScenes val as a Slurm job array: one array task per shard (whole
# scenes, round-robin), each writing its metric accumulators to $STATES/shard-<i>.json.
# `powerbev evaluate` reads its shard from SLURM_ARRAY_TASK_ID / _MIN / _COUNT, so the array's
# range is the only place the shard count is written. Then merge (deploy/slurm/merge.sbatch):
#
#   jid=$(sbatch --parsable deploy/slurm/evaluate.sbatch)
#   sbatch --dependency=afterok:$jid deploy/slurm/merge.sbatch
#
# Not run on a Slurm cluster in this project (there is none here): scripts/tests/test_deploy.py
# runs this script as two array tasks would (the SLURM_* variables set by hand) and the merge,
# and checks the report equals one unsharded run.
#SBATCH --job-name=powerbev-eval
#SBATCH --array=0-7
#SBATCH --cpus-per-task=8
#SBATCH --mem=8G
#SBATCH --time=04:00:00
#SBATCH --requeue
#SBATCH --output=logs/powerbev-eval-%A_%a.log
set -euo pipefail
POWERBEV=${POWERBEV:-/shared/powerbev/bin/powerbev}
NUSCENES=${NUSCENES:-/shared/datasets/nuscenes}
WEIGHTS=${WEIGHTS:-/shared/checkpoints/powerbev.safetensors}
STATES=${STATES:-/shared/eval-states/powerbev-val}
VERSION=${VERSION:-v1.0-trainval}
SPLIT=${SPLIT:-val}
mkdir -p "$STATES"
# --skip-existing: a requeued (preempted) task resumes from its state file.
exec "$POWERBEV" --threads "$SLURM_CPUS_PER_TASK" evaluate \
  --nuscenes "$NUSCENES" --version "$VERSION" --split "$SPLIT" --weights "$WEIGHTS" \
  --state "$STATES/shard-{shard}.json" --skip-existing --json
