#!/usr/bin/env bash
# Training throughput (samples/s) of the configs in scripts/compare.sh and of
# the paper-scale FusionLoc / AtLoc (ResNet-34, 256 x 256, batch 8), a few
# batches each, on the CPU. Numbers for docs/PERFORMANCE.md. Each line
# gives the epoch's samples/s (every batch over the epoch's wall time: the
# first step's one-time costs and loader waits included) and the steady
# state (batch / the median step).
#   BIN=target/release/fusionloc scripts/train-throughput.sh
# Environment:
#   ONLY=name[,name...]  run only these configs (names as printed, e.g.
#                        ONLY=r34-fusionloc-bn-b8); default: all of them
#   LIST=1               print "name args..." per selected config and run
#                        nothing (scripts/train-vs-pytorch.sh reads it)
#   BATCHES=4            batches of the small configs; R34_BATCHES=3 of the
#                        ResNet-34 ones
set -euo pipefail
BIN=${BIN:-target/release/fusionloc}
OUT=${OUT:-/tmp/fusionloc-throughput}
BATCHES=${BATCHES:-4}
R34_BATCHES=${R34_BATCHES:-3}
ONLY=${ONLY:-}
LIST=${LIST:-}
data="$OUT/set01"
if [[ -z $LIST ]]; then
  mkdir -p "$OUT"
  [[ -f "$data/site.toml" ]] || FUSIONLOC_LOG=warn "$BIN" sim generate --site set01 --seed 0 --scale 0.05 --out "$data" >/dev/null
fi

selected() {  # name
  [[ -z $ONLY || ",$ONLY," == *",$1,"* ]]
}

measure() {  # name, args...
  local name=$1; shift
  selected "$name" || return 0
  if [[ -n $LIST ]]; then
    echo "$name $*"
    return 0
  fi
  local start end summary wait median first batch steady
  start=$(date +%s.%N)
  summary=$(FUSIONLOC_LOG=warn "$BIN" train --data "$data" --epochs 1 --quiet --out "$OUT/$name.safetensors" "$@")
  end=$(date +%s.%N)
  # "... samples/s, W % of the time waiting for the loader)" (train's summary line)
  wait=$(sed -n 's/.* \([0-9.]*\) % of the time waiting for the loader.*/\1/p' <<<"$summary")
  # "steps: N, median M s, first F s (...)" (builds before the line existed: nan)
  median=$(sed -n 's/^steps: [0-9]*, median \([0-9.]*\) s, first.*/\1/p' <<<"$summary")
  first=$(sed -n 's/^steps: .*, first \([0-9.]*\) s.*/\1/p' <<<"$summary")
  batch=$(sed -n 's/.*--batch \([0-9]*\).*/\1/p' <<<"$*")
  steady=$(awk -v b="$batch" -v m="${median:-0}" 'BEGIN { if (m > 0) printf "%.2f", b / m; else print "nan" }')
  # fields: name, samples/s over the epoch (first step and loader included),
  # steady samples/s (batch / median step)
  printf '%-28s %8.2f samples/s  steady %8s samples/s (median step %s s, first %s s)  loader wait %5s %%  (%.0f s wall incl. setup and final eval)\n' "$name" \
    "$(tail -1 "$OUT/$name.safetensors.metrics.csv" | cut -d, -f8)" "$steady" "${median:-?}" "${first:-?}" \
    "${wait:-?}" "$(echo "$end - $start" | bc)"
}

small=(--backbone small --image-size 64 --points 256 --d-img 128 --d-scan 128 --heads 2 --layers 2 --batch 32 --max-batches "$BATCHES")
measure compare-atloc        --variant atloc "${small[@]}"
measure compare-pointloc     --variant pointloc "${small[@]}"
measure compare-concat       --variant concat "${small[@]}"
measure compare-fusionloc-ln --variant fusionloc --norm ln "${small[@]}"
measure compare-fusionloc-bn --variant fusionloc --norm bn "${small[@]}"
r34=(--backbone resnet34 --image-size 256 --points 1024 --d-img 256 --d-scan 256 --heads 2 --layers 6 --batch 8 --max-batches "$R34_BATCHES")
measure r34-atloc-b8         --variant atloc "${r34[@]}"
measure r34-fusionloc-bn-b8  --variant fusionloc --norm bn "${r34[@]}"
