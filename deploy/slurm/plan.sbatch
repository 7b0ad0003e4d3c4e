#!/usr/bin/env bash
# neuraloc: a building mapped as independent jobs on Slurm, step 1 of 3.
# Submit this one script from the repository root:  sbatch deploy/slurm/plan.sbatch
# It plans, then submits the array job (one task per submap) and the merge after it.
# Every node must see $NEURALOC_ROOT (the dataset, models, config and output).
#SBATCH --job-name=neuraloc-plan
#SBATCH --cpus-per-task=4
#SBATCH --mem=4G
#SBATCH --time=04:00:00
#SBATCH --output=neuraloc-plan-%j.log
set -euo pipefail
: "${NEURALOC_ROOT:=$HOME/neuraloc-run}"
export NEURALOC_ROOT NEURALOC_MODELS="${NEURALOC_MODELS:-$NEURALOC_ROOT/models}"
DATASET=${DATASET:-$NEURALOC_ROOT/data/building}
MAP=${MAP:-$NEURALOC_ROOT/maps/building.nlmap}
CONFIG=${CONFIG:-$NEURALOC_ROOT/run.toml}
export DATASET MAP CONFIG

neuraloc map "$DATASET" --out "$MAP" --config "$CONFIG" --plan
N=$(jq '.partition.submaps | length' "$MAP.parts/plan.json")
# Slurm runs a copy of this script, so its siblings are found from the submit folder.
here=${NEURALOC_SLURM_DIR:-$SLURM_SUBMIT_DIR/deploy/slurm}
array=$(sbatch --parsable --export=ALL --array="0-$((N - 1))" "$here/submap.sbatch")
sbatch --export=ALL --dependency="afterok:$array" "$here/merge.sbatch"
echo "plan.sbatch: $N submap(s): array job $array, merge after it"
