#!/usr/bin/env bash
# Training step speed of our trainer against a PyTorch eager peer
# (benches/peers/fusionloc_train.py) on the same CPU, same configs, run
# interleaved in rounds so that drifting machine load hits both sides alike
# (issue 16). Each round runs every config once per side, the side that
# goes first alternating between rounds.
#   BIN=target/release/fusionloc scripts/train-vs-pytorch.sh
# Environment:
#   BIN=target/release/fusionloc    our binary
#   PY=/tmp/peers-venv/bin/python   a Python with torch + torchvision
#   ROUNDS=3
#   CONFIGS=r34-atloc-b8,r34-fusionloc-bn-b8   names from scripts/train-throughput.sh
#                                   (the paper-scale lines; "all" = every config there)
#   THREADS=2                       torch.set_num_threads of the peer
#   OUT=/tmp/fusionloc-vs-pytorch   data set, models, raw results (results.csv)
#   OPS=1                           also run our trainer on candle's tensor ops
#                                   (FUSIONLOC_NO_TRAIN_KERNELS=1, the path before
#                                   issue 16) as a third side, "rust-ops"
#   BEFORE=path/to/old/fusionloc    also run another build of ours (e.g. one from
#                                   an earlier commit) as a side, "rust-before"
# The Rust side runs scripts/train-throughput.sh with ONLY=<config>: its
# samples/s is metrics.csv's, i.e. every batch of the one epoch (the first
# included) over the epoch's wall time, loader included. The peer runs the
# same number of steps (--warmup 0, --steps = the config's --max-batches) on
# synthetic inputs built once (no loader): "torch mean" is samples over the
# total time of those steps (the Rust accounting minus data loading),
# "torch median" is from the median step (steady state).
# Run it in a quiet window: with a busy second core torch's OpenMP threads
# wait for each other at every op (the peer at --threads 2 ran 2-4x slower
# than at --threads 1 on the loaded VM, see the peer's docstring).
set -euo pipefail
here=$(cd "$(dirname "$0")" && pwd)
root=$(cd "$here/.." && pwd)
BIN=${BIN:-target/release/fusionloc}
PY=${PY:-/tmp/peers-venv/bin/python}
ROUNDS=${ROUNDS:-3}
CONFIGS=${CONFIGS:-r34-atloc-b8,r34-fusionloc-bn-b8}
THREADS=${THREADS:-2}
OUT=${OUT:-/tmp/fusionloc-vs-pytorch}
OPS=${OPS:-0}
BEFORE=${BEFORE:-}
peer="$root/benches/peers/fusionloc_train.py"

[[ -x $BIN ]] || { echo "no binary at BIN=$BIN (cargo build --release)" >&2; exit 1; }
"$PY" -c 'import torch, torchvision' 2>/dev/null ||
  { echo "PY=$PY cannot import torch and torchvision (see $peer)" >&2; exit 1; }
[[ $CONFIGS == all ]] && CONFIGS=
mkdir -p "$OUT"
results="$OUT/results.csv"
echo "round,config,side,samples_per_s,extra" >"$results"

# "name args..." per config, from train-throughput.sh itself (one source of truth).
mapfile -t lines < <(LIST=1 ONLY="$CONFIGS" bash "$here/train-throughput.sh")
[[ ${#lines[@]} -gt 0 ]] || { echo "no config matches CONFIGS=$CONFIGS" >&2; exit 1; }

run_rust() {  # name
  local line
  line=$(ONLY="$1" BIN="$BIN" OUT="$OUT" bash "$here/train-throughput.sh")
  echo "  rust  $line" >&2
  # "mean,steady" (fields 2 and 5 of train-throughput's line)
  awk '{print $2 "," $5}' <<<"$line"
}

run_torch() {  # name, train args...
  local name=$1; shift
  local args=() steps=3
  while [[ $# -gt 0 ]]; do
    case $1 in
      --max-batches) steps=$2; shift 2 ;;
      *) args+=("$1"); shift ;;
    esac
  done
  local csv
  csv=$("$PY" "$peer" "${args[@]}" --steps "$steps" --warmup 0 --threads "$THREADS" --name "$name" --csv)
  echo "  torch $csv" >&2
  # name,variant,params,batch,steps,ms_median,ms_min,ms_max,sps_median,sps_mean
  awk -F, '{print $10 "," $9}' <<<"$csv"
}

for ((r = 1; r <= ROUNDS; r++)); do
  echo "round $r/$ROUNDS" >&2
  for line in "${lines[@]}"; do
    read -r -a words <<<"$line"
    name=${words[0]}
    args=("${words[@]:1}")
    if ((r % 2)); then order=(rust torch); else order=(torch rust); fi
    ((OPS)) && order+=(rust-ops)
    [[ -n $BEFORE ]] && order+=(rust-before)
    for side in "${order[@]}"; do
      if [[ $side == rust* ]]; then
        case $side in
          rust) IFS=, read -r mean steady < <(run_rust "$name") ;;
          rust-before) IFS=, read -r mean steady < <(BIN="$BEFORE" run_rust "$name") ;;
          rust-ops) IFS=, read -r mean steady < <(FUSIONLOC_NO_TRAIN_KERNELS=1 run_rust "$name") ;;
        esac
        echo "$r,$name,$side,$mean," >>"$results"
        echo "$r,$name,$side-steady,$steady," >>"$results"
      else
        IFS=, read -r mean median < <(run_torch "$name" "${args[@]}")
        echo "$r,$name,torch-mean,$mean," >>"$results"
        echo "$r,$name,torch-median,$median," >>"$results"
      fi
    done
  done
done

# Table: per config and side the median over rounds [min, max] of samples/s.
echo
printf '%-24s %-22s %-22s %-22s %-22s %-11s %s\n' config "rust (epoch)" "torch mean" \
  "rust steady" "torch median" "rust/torch" "steady/median"
for line in "${lines[@]}"; do
  name=${line%% *}
  stats() {  # side -> "median min max"
    awk -F, -v n="$name" -v s="$1" '$2 == n && $3 == s {print $4}' "$results" | sort -g |
      awk '$1 != "nan" {v[++n] = $1} END {
        if (n == 0) { print "nan nan nan"; exit }
        m = (n % 2) ? v[(n + 1) / 2] : (v[n / 2] + v[n / 2 + 1]) / 2
        printf "%.3f %.3f %.3f\n", m, v[1], v[n] }'
  }
  read -r rm rlo rhi < <(stats rust)
  read -r tm tlo thi < <(stats torch-mean)
  read -r dm dlo dhi < <(stats torch-median)
  read -r sm slo shi < <(stats rust-steady)
  if [[ -n $BEFORE ]]; then
    read -r bm blo bhi < <(stats rust-before)
    read -r bsm bslo bshi < <(stats rust-before-steady)
    printf '%-24s rust before (%s): %.2f [%.2f, %.2f] samples/s, steady %s [%s, %s]\n' "$name" "$BEFORE" \
      "$bm" "$blo" "$bhi" "$bsm" "$bslo" "$bshi"
  fi
  if ((OPS)); then
    read -r om olo ohi < <(stats rust-ops)
    printf '%-24s rust on tensor ops: %.2f [%.2f, %.2f] samples/s\n' "$name" "$om" "$olo" "$ohi"
  fi
  ratio() { awk -v a="$1" -v b="$2" 'BEGIN { if (b > 0 && a == a + 0) printf "%.2fx", a / b; else print "-" }'; }
  printf '%-24s %-22s %-22s %-22s %-22s %-11s %s\n' "$name" \
    "$(printf '%.2f [%.2f, %.2f]' "$rm" "$rlo" "$rhi")" \
    "$(printf '%.2f [%.2f, %.2f]' "$tm" "$tlo" "$thi")" \
    "$(printf '%s [%s, %s]' "$sm" "$slo" "$shi")" \
    "$(printf '%.2f [%.2f, %.2f]' "$dm" "$dlo" "$dhi")" \
    "$(ratio "$rm" "$tm")" "$(ratio "$sm" "$dm")"
done
echo "(rust: every batch of the epoch over its wall time, first step and loader included;"
echo " rust steady: batch / median step; torch mean: all its steps, median: its median step)"
echo "(${ROUNDS} rounds; raw numbers in $results; torch threads $THREADS)"
