#!/bin/bash
# Merges the shard states of deploy/slurm/evaluate.sbatch into one run's report (exit 2, with
# the reason, if a shard is missing, unfinished, or of other weights/config).
# Not run on a Slurm cluster here; scripts/tests/test_deploy.py runs it after the array's tasks.
#SBATCH --job-name=powerbev-eval-merge
#SBATCH --cpus-per-task=1
#SBATCH --time=00:10:00
#SBATCH --output=logs/powerbev-eval-merge-%j.log
set -euo pipefail
POWERBEV=${POWERBEV:-/shared/powerbev/bin/powerbev}
STATES=${STATES:-/shared/eval-states/powerbev-val}
"$POWERBEV" evaluate --merge "$STATES"/shard-*.json --json > "$STATES/report.json"
cat "$STATES/report.json"
