#!/usr/bin/env bash
# neuraloc: step 2 of 3, one submap per array task (submitted by plan.sbatch with
# --array=0-(N-1)). A task that is preempted is requeued and resumes from its checkpoint in
# $MAP.parts/; a finished part is kept, so rerunning a finished task is a no-op.
#SBATCH --job-name=neuraloc-submap
#SBATCH --cpus-per-task=2
#SBATCH --mem=4G
#SBATCH --time=04:00:00
#SBATCH --requeue
#SBATCH --output=neuraloc-submap-%A-%a.log
set -euo pipefail
neuraloc map "$DATASET" --out "$MAP" --config "$CONFIG" --submap "$SLURM_ARRAY_TASK_ID"
