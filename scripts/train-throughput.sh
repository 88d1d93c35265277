#!/usr/bin/env bash
# Training throughput (samples/s) of the configs in scripts/compare.sh and of
# the paper-scale FusionLoc / AtLoc (ResNet-34, 256 x 256, batch 8), a few
# batches each, on the CPU. Numbers for docs/PERFORMANCE.md.
#   BIN=target/release/fusionloc scripts/train-throughput.sh
set -euo pipefail
BIN=${BIN:-target/release/fusionloc}
OUT=${OUT:-/tmp/fusionloc-throughput}
BATCHES=${BATCHES:-4}
mkdir -p "$OUT"
data="$OUT/set01"
[[ -f "$data/site.toml" ]] || FUSIONLOC_LOG=warn "$BIN" sim generate --site set01 --seed 0 --scale 0.05 --out "$data" >/dev/null

measure() {  # name, args...
  local name=$1; shift
  local start end
  start=$(date +%s.%N)
  FUSIONLOC_LOG=warn "$BIN" train --data "$data" --epochs 1 --quiet --out "$OUT/$name.safetensors" "$@" >/dev/null
  end=$(date +%s.%N)
  printf '%-28s %8.2f samples/s  (%.0f s wall incl. setup and final eval)\n' "$name" \
    "$(tail -1 "$OUT/$name.safetensors.metrics.csv" | cut -d, -f8)" "$(echo "$end - $start" | bc)"
}

small=(--backbone small --image-size 64 --points 256 --d-img 128 --d-scan 128 --heads 2 --layers 2 --batch 32 --max-batches "$BATCHES")
measure compare-atloc        --variant atloc "${small[@]}"
measure compare-pointloc     --variant pointloc "${small[@]}"
measure compare-concat       --variant concat "${small[@]}"
measure compare-fusionloc-ln --variant fusionloc --norm ln "${small[@]}"
measure compare-fusionloc-bn --variant fusionloc --norm bn "${small[@]}"
r34=(--backbone resnet34 --image-size 256 --points 1024 --d-img 256 --d-scan 256 --heads 2 --layers 6 --batch 8 --max-batches 3)
measure r34-atloc-b8         --variant atloc "${r34[@]}"
measure r34-fusionloc-bn-b8  --variant fusionloc --norm bn "${r34[@]}"
