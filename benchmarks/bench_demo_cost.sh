#!/bin/bash
# The cold demo of two commits, one after the other on this machine (compare them only within one
# run: the machines here differ by ~2x between CPU models). Each gets an empty MMN_DATA_ROOT, so the
# world, its maps, the held-out test data and the evaluation are all timed.
#
#   bash benchmarks/bench_demo_cost.sh ccbf009            # that commit against HEAD
#   bash benchmarks/bench_demo_cost.sh OLD NEW [WORKDIR]  # two commits; WORKDIR keeps the outputs
#
# Prints "<commit> cold <seconds> s (data <s> s)" per commit. Needs ~4 GB of disk per commit and,
# on 2 cores, about an hour for both.
set -euo pipefail
REPO=$(git -C "$(dirname "$0")/.." rev-parse --show-toplevel)
OLD=${1:?usage: bench_demo_cost.sh OLD_COMMIT [NEW_COMMIT] [WORKDIR]}
NEW=${2:-HEAD}
WORK=${3:-$(mktemp -d)}
PY=${PYTHON:-python}
for commit in "$OLD" "$NEW"; do
  sha=$(git -C "$REPO" rev-parse --short "$commit")
  dir="$WORK/$sha"
  rm -rf "$dir" && mkdir -p "$dir/data"
  git clone -q "$REPO" "$dir/code" && git -C "$dir/code" checkout -q "$sha"
  start=$(date +%s.%N)
  (cd "$dir/code" && MMN_DATA_ROOT="$dir/data" "$PY" -m mmn demo --out "$dir/out" --no-progress > "$dir/demo.log" 2>&1)
  end=$(date +%s.%N)
  data=$(grep -o "data ready in [0-9]* s" "$dir/demo.log" | grep -o "[0-9]*" || echo "?")
  echo "$sha cold $("$PY" -c "print(round($end - $start))") s (data $data s)"
done
echo "outputs in $WORK"
