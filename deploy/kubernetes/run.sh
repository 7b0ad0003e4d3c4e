#!/usr/bin/env bash
# Runs neuraloc-map.yaml's three steps in order: the plan, the Indexed Job with one pod per
# submap, the merge. Needs kubectl (pointed at the cluster and namespace), python3 and envsubst.
# Usage: deploy/kubernetes/run.sh [neuraloc-map.yaml]
set -euo pipefail
manifest=${1:-"$(dirname "$0")/neuraloc-map.yaml"}
timeout=${NEURALOC_JOB_TIMEOUT:-24h}

# One object of the manifest, by its metadata name, with ${SUBMAPS} filled in.
object() {
  SUBMAPS=${SUBMAPS:-1} envsubst '${SUBMAPS}' <"$manifest" | python3 -c '
import sys
name = sys.argv[1]
docs = sys.stdin.read().split("\n---\n")
print("\n---\n".join(d for d in docs if f"name: {name}\n" in d))
' "$1"
}

step() {
  object "$1" | kubectl apply -f -
  kubectl wait --for=condition=complete "job/$1" --timeout="$timeout"
}

step neuraloc-plan
# The plan step's last line: "wrote .../plan.json: N submap(s) ...".
SUBMAPS=$(kubectl logs job/neuraloc-plan | sed -n 's/.*: \([0-9][0-9]*\) submap(s).*/\1/p' | tail -1)
[ -n "$SUBMAPS" ] || { echo "run.sh: no submap count in the plan job's log" >&2; exit 1; }
export SUBMAPS
echo "run.sh: $SUBMAPS submap(s)"
step neuraloc-submaps
step neuraloc-merge
echo "run.sh: done; the map is /storage/maps/building.nlmap on the volume"
