#!/usr/bin/env bash
# The paper's comparison (Sec. IV-C/D) at a CPU scale: AtLoc, PointLoc, Concat,
# FusionLoc-LN and FusionLoc-BN on simulated set01 and set02, with the same
# settings for every method. Writes, under $OUT:
#   data/<site>/                    the generated datasets
#   models/<site>-<method>.safetensors (+ .metrics.csv, .ckpt.safetensors)
#   results/<site>-<method>.json    `fusionloc eval --json` of the eval split
#   plots/<site>-<method>/          error maps per eval sequence + training curves
#   results/<site>-baselines.json   `fusionloc eval --baselines` (mean pose, nearest scan / image)
#   summary.md                      one table per site (average median / mean), baselines included
#
# Every setting can be overridden from the environment, e.g.
#   EPOCHS=2 SCALE01=0.02 SCALE02=0.005 scripts/compare.sh          (smoke test)
#   OUT=/tmp/cmp EPOCHS=60 scripts/compare.sh
#   UNCERTAINTY=1 METHODS="atloc fusionloc-bn" scripts/compare.sh  (models with the
#       uncertainty head; summary.md then also has the keep-fraction tables)
#   DATA=/tmp/cmp/data DATA_SEED=0 SEED=1 OUT=/tmp/cmp/seed-1 scripts/compare.sh
#       (another training seed on datasets shared between runs; scripts/compare-seeds.sh
#       does this for several seeds and reports mean ± sd)
# Methods: atloc pointloc concat fusionloc-ln fusionloc-bn, and pointloc-channel
# (PointLoc with the per-channel gate instead of the paper's per-point attention).
# Sites already generated (data/<site>/site.toml present) are reused; runs
# whose results/<site>-<method>.json exists are skipped (delete to rerun).
set -euo pipefail

OUT=${OUT:-runs/compare}
BIN=${BIN:-}
SEED=${SEED:-0}               # training seed (initialisation, shuffling, crops)
DATA_SEED=${DATA_SEED:-$SEED}  # simulator seed of generated sites
DATA=${DATA:-$OUT/data}        # where the sites are generated (or reused)
SITES=${SITES:-"set01 set02"}
METHODS=${METHODS:-"atloc pointloc concat fusionloc-ln fusionloc-bn"}
SCALE01=${SCALE01:-1}        # sequence length scale (1: the paper's lengths)
SCALE02=${SCALE02:-1}
STRIDE01=${STRIDE01:-20}     # set01: keep 1 frame in 20: 10 x ~20 samples covering the whole run
STRIDE02=${STRIDE02:-100}    # set02: ~4800/7800/6400 -> ~48/78/64 over the same long paths
EPOCHS=${EPOCHS:-40}
EVAL_EVERY=${EVAL_EVERY:-10}
BATCH=${BATCH:-32}
LR=${LR:-1e-3}
WD=${WD:-1e-4}
BACKBONE=${BACKBONE:-small}
IMAGE_SIZE=${IMAGE_SIZE:-64}
POINTS=${POINTS:-256}
D=${D:-128}                  # d_I = d_P
HEADS=${HEADS:-2}
LAYERS=${LAYERS:-2}
DEVICE=${DEVICE:-cpu}
JITTER=${JITTER:-1}          # 0: no colour jitter (random crops stay on)
UNCERTAINTY=${UNCERTAINTY:-0} # 1: train with --uncertainty (docs/MODEL.md)
UNCERTAINTY_LOSS=${UNCERTAINTY_LOSS:-nll}  # with UNCERTAINTY=1: nll (default) | detached
SCAN_ATTENTION=${SCAN_ATTENTION:-point}  # point (the paper) | channel (models before the option)
LOSS_REDUCTION=${LOSS_REDUCTION:-sum}    # sum (the paper) | mean (AtLoc's L1Loss; models before the option)

if [[ -z "$BIN" ]]; then
  cargo build --release --quiet
  BIN=target/release/fusionloc
fi

jitter=()
[[ "$JITTER" == 0 ]] && jitter=(--no-jitter)
[[ "$UNCERTAINTY" == 1 ]] && jitter+=(--uncertainty --uncertainty-loss "$UNCERTAINTY_LOSS")
mkdir -p "$DATA" "$OUT/models" "$OUT/results" "$OUT/plots"
echo "settings: epochs=$EPOCHS batch=$BATCH lr=$LR wd=$WD backbone=$BACKBONE image=$IMAGE_SIZE points=$POINTS d=$D heads=$HEADS layers=$LAYERS jitter=$JITTER uncertainty=$UNCERTAINTY uncertainty_loss=$UNCERTAINTY_LOSS scan_attention=$SCAN_ATTENTION loss_reduction=$LOSS_REDUCTION seed=$SEED data_seed=$DATA_SEED scale01=$SCALE01 stride01=$STRIDE01 scale02=$SCALE02 stride02=$STRIDE02" | tee "$OUT/settings.txt"

for site in $SITES; do
  case $site in
    set01) scale=$SCALE01; stride=$STRIDE01 ;;
    set02) scale=$SCALE02; stride=$STRIDE02 ;;
    *) scale=${SCALE:-1}; stride=${STRIDE:-20} ;;
  esac
  data="$DATA/$site"
  if [[ ! -f "$data/site.toml" ]]; then
    "$BIN" sim generate --site "$site" --seed "$DATA_SEED" --scale "$scale" --stride "$stride" --out "$data"
  fi
  baselines="$OUT/results/$site-baselines.json"
  [[ -f "$baselines" ]] || "$BIN" eval --data "$data" --baselines --json-out "$baselines" > /dev/null
  for method in $METHODS; do
    attention=$SCAN_ATTENTION
    case $method in
      atloc)        args=(--variant atloc) ;;
      pointloc)     args=(--variant pointloc) ;;
      pointloc-channel) args=(--variant pointloc); attention=channel ;;
      concat)       args=(--variant concat) ;;
      fusionloc-ln) args=(--variant fusionloc --norm ln) ;;
      fusionloc-bn) args=(--variant fusionloc --norm bn) ;;
      *) echo "unknown method $method" >&2; exit 2 ;;
    esac
    model="$OUT/models/$site-$method.safetensors"
    result="$OUT/results/$site-$method.json"
    [[ -f "$result" ]] && { echo "skip $site $method (have $result)"; continue; }
    echo "== $site $method"
    start=$(date +%s)
    FUSIONLOC_LOG=${FUSIONLOC_LOG:-warn} "$BIN" train --data "$data" "${args[@]}" \
      --backbone "$BACKBONE" --image-size "$IMAGE_SIZE" --points "$POINTS" \
      --d-img "$D" --d-scan "$D" --heads "$HEADS" --layers "$LAYERS" \
      --epochs "$EPOCHS" --batch "$BATCH" --lr "$LR" --weight-decay "$WD" \
      --seed "$SEED" --eval-every "$EVAL_EVERY" --device "$DEVICE" --quiet "${jitter[@]}" \
      --scan-attention "$attention" --loss-reduction "$LOSS_REDUCTION" \
      --out "$model"
    echo "$site $method: $(( $(date +%s) - start )) s" | tee -a "$OUT/times.txt"
    "$BIN" eval --data "$data" --model "$model" --plots "$OUT/plots/$site-$method" \
      --json-out "$result" --device "$DEVICE"
  done
done

# Summary tables (average over eval sequences of the median / mean errors).
{
  echo "# Comparison at CPU scale"
  echo
  echo '```'
  cat "$OUT/settings.txt"
  echo '```'
  for site in $SITES; do
    echo
    echo "## $site"
    echo
    echo "| method | median | mean |"
    echo "|---|---|---|"
    for method in $METHODS; do
      f="$OUT/results/$site-$method.json"
      [[ -f "$f" ]] || continue
      jq -r '.report.average | "\(.median_position_m) \(.median_orientation_deg) \(.mean_position_m) \(.mean_orientation_deg)"' "$f" |
        awk -v m="$method" '{ printf "| %s | %.2f m, %.2f° | %.2f m, %.2f° |\n", m, $1, $2, $3, $4 }' 
    done
    f="$OUT/results/$site-baselines.json"
    if [[ -f "$f" ]]; then
      jq -r '.baselines | to_entries[] | "\(.key) \(.value.average.median_position_m) \(.value.average.median_orientation_deg) \(.value.average.mean_position_m) \(.value.average.mean_orientation_deg)"' "$f" |
        awk '{ printf "| baseline: %s | %.2f m, %.2f° | %.2f m, %.2f° |\n", $1, $2, $3, $4, $5 }'
    fi
    if [[ "$UNCERTAINTY" == 1 ]]; then
      echo
      echo "Keeping the most certain predictions (pooled mean / median errors; reduction of the mean vs keeping all):"
      echo
      echo "| method | keep | mean | median | mean reduction (pos / ori) | oracle bound (pos / ori) |"
      echo "|---|---|---|---|---|---|"
      for method in $METHODS; do
        f="$OUT/results/$site-$method.json"
        [[ -f "$f" ]] || continue
        jq -r '.uncertainty.keep[] | "\(.keep_percent) \(.mean_position_m) \(.mean_orientation_deg) \(.median_position_m) \(.median_orientation_deg) \(.mean_position_reduction_pct) \(.mean_orientation_reduction_pct) \(.oracle_mean_position_reduction_pct) \(.oracle_mean_orientation_reduction_pct)"' "$f" |
          awk -v m="$method" '{ printf "| %s | %d %% | %.2f m, %.2f° | %.2f m, %.2f° | %.1f %% / %.1f %% | %.1f %% / %.1f %% |\n", m, $1, $2, $3, $4, $5, $6, $7, $8, $9 }'
      done
      echo
      echo "| method | AUSE pos / ori (combined) | ±2σ coverage x / y / θ (raw aleatoric) | ±2σ x / y / θ (calibrated, 2-fold) |"
      echo "|---|---|---|---|"
      for method in $METHODS; do
        f="$OUT/results/$site-$method.json"
        [[ -f "$f" ]] || continue
        jq -r '.uncertainty | "\(.ause_by_score.combined.position) \(.ause_by_score.combined.orientation) \(.calibration.check.aleatoric_raw.within_2sigma | map(.*100) | join(" ")) \(.calibration.check.total_calibrated.within_2sigma | map(.*100) | join(" "))"' "$f" |
          awk -v m="$method" '{ printf "| %s | %.3f / %.3f | %.0f / %.0f / %.0f %% | %.0f / %.0f / %.0f %% |\n", m, $1, $2, $3, $4, $5, $6, $7, $8 }'
      done
    fi
  done
} > "$OUT/summary.md"
cat "$OUT/summary.md"
