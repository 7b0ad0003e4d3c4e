#!/usr/bin/env bash
# neuraloc: step 3 of 3, after every array task succeeded: the parts merged into $MAP.
#SBATCH --job-name=neuraloc-merge
#SBATCH --cpus-per-task=1
#SBATCH --mem=2G
#SBATCH --time=01:00:00
#SBATCH --output=neuraloc-merge-%j.log
set -euo pipefail
neuraloc map "$DATASET" --out "$MAP" --config "$CONFIG" --merge
