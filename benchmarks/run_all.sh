#!/usr/bin/env bash
# Runs every livepose benchmark and keeps what each printed in benchmarks/results/<date>/.
# Usage: bash benchmarks/run_all.sh   (from the project root, after `make setup`)
# Needs ../shared (the hololens sample) beside the project. Takes ~6 minutes on 2 idle cores.
set -euo pipefail
cd "$(dirname "$0")/.."
LP=${LP:-.venv/bin/livepose}
out=benchmarks/results/$(date +%Y-%m-%d)
mkdir -p "$out"
run() {  # name, then the livepose bench arguments
  local name=$1; shift
  echo "== livepose bench $*" | tee "$out/$name.txt"
  "$LP" bench "$@" 2>&1 | tee -a "$out/$name.txt"
  tail -n 1 "$out/$name.txt" > "$out/$name.json"
}
run tsdf_4cm tsdf dataset.root=../shared/data/hololens-000 tsdf.voxel_size=0.04
run tsdf_2cm tsdf dataset.root=../shared/data/hololens-000 tsdf.voxel_size=0.02
run render render
run eval eval
run posestream posestream lines=2000000
run viewer viewer reps=1
echo "results in $out"
