#!/usr/bin/env bash
# The first findings of the two features added by docs/extending.md's recipes (issue 25):
# the delay margin of the peer model `extrapolate` beside the recorded ones, and the largest
# actuator dead band each formation tolerates (predict, delay 0). Appends to
# docs/findings/extending/{extrapolate,deadband}.jsonl; run from the repository's root.
set -euo pipefail
out=docs/findings/extending
mkdir -p "$out"
for f in arrowhead double_platoon line column; do
  trailerflock margin "$f" --peer-model extrapolate --max-delay 3 --t-max 800 --accept-t-max \
    --json "$out/extrapolate.jsonl"
done
for f in arrowhead double_platoon line column; do
  trailerflock margin "$f" --peer-model predict --over deadband --low 1e-6 --high 1 \
    --tol 1e-6 --json "$out/deadband.jsonl"
done
