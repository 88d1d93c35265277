#!/usr/bin/env bash
# The comparison of scripts/compare-seeds.sh on a world that changes (issue 34):
# each site generated once over DAYS days (docs/SIMULATOR.md "Days"), every
# method trained per seed on the train split (days 1..DAYS-1) and evaluated on
# the three benchmark splits: same-day (day 1's eval sequences), next-day (the
# last day's eval routes, with its furniture, people and light) and anywhere
# (kidnapped poses on the last day). Writes, under $OUT:
#   data/<site>/                      the sites (simulator seed DATA_SEED)
#   results/<site>-baselines-<split>.json   the training-free baselines per split
#   seed-<s>/models/<site>-<method>.safetensors, seed-<s>/results/<site>-<method>-<split>.json
#   summary.md                        per site and split: mean ± sd over seeds,
#                                     the baselines, Welch's t of every pair
#
# Settings as docs/RESULTS.md's comparison unless overridden, e.g. baselines only:
#   OUT=/tmp/days METHODS= SEEDS= scripts/compare-days.sh
# Runs whose results exist are skipped (an interrupted run resumes).
set -euo pipefail

OUT=${OUT:-runs/compare-days}
SEEDS=${SEEDS-"0 1 2"}
SITES=${SITES:-"set01 set02"}
METHODS=${METHODS-"atloc pointloc pointloc-channel concat fusionloc-ln fusionloc-bn"}
SPLITS=${SPLITS:-"same-day next-day anywhere"}
DATA_SEED=${DATA_SEED:-0}
DAYS=${DAYS:-3}
STRIDE01=${STRIDE01:-5}
STRIDE02=${STRIDE02:-25}
ANYWHERE01=${ANYWHERE01:-240}   # as many kidnapped poses as same-day samples
ANYWHERE02=${ANYWHERE02:-255}
CHANGES=${CHANGES:-1}
BUSY=${BUSY:-1}
LIGHT=${LIGHT:-1}
EPOCHS=${EPOCHS:-25}
BATCH=${BATCH:-16}
LR=${LR:-1e-3}
WD=${WD:-1e-4}
BACKBONE=${BACKBONE:-small}
IMAGE_SIZE=${IMAGE_SIZE:-64}
POINTS=${POINTS:-256}
D=${D:-128}
HEADS=${HEADS:-2}
LAYERS=${LAYERS:-2}
DEVICE=${DEVICE:-cpu}
UNCERTAINTY=${UNCERTAINTY:-0}   # 1: train with --uncertainty (keep tables in the eval JSON)

if [[ -z "${BIN:-}" ]]; then
  cargo build --release --quiet
  BIN=target/release/fusionloc
fi
extra=(--no-jitter)
[[ "$UNCERTAINTY" == 1 ]] && extra+=(--uncertainty)

mkdir -p "$OUT/results"
echo "settings: days=$DAYS changes=$CHANGES busy=$BUSY light=$LIGHT data_seed=$DATA_SEED stride01=$STRIDE01 stride02=$STRIDE02 anywhere01=$ANYWHERE01 anywhere02=$ANYWHERE02 epochs=$EPOCHS batch=$BATCH lr=$LR wd=$WD backbone=$BACKBONE image=$IMAGE_SIZE points=$POINTS d=$D heads=$HEADS layers=$LAYERS uncertainty=$UNCERTAINTY jitter=0" | tee "$OUT/settings.txt"

for site in $SITES; do
  case $site in
    set01) stride=$STRIDE01; anywhere=$ANYWHERE01 ;;
    set02) stride=$STRIDE02; anywhere=$ANYWHERE02 ;;
    *) stride=${STRIDE:-20}; anywhere=${ANYWHERE:-100} ;;
  esac
  data="$OUT/data/$site"
  if [[ ! -f "$data/site.toml" ]]; then
    "$BIN" sim generate --site "$site" --seed "$DATA_SEED" --stride "$stride" --days "$DAYS" \
      --changes "$CHANGES" --busy "$BUSY" --light "$LIGHT" --anywhere "$anywhere" --out "$data"
  fi
  "$BIN" data check "$data" --no-decode > "$OUT/results/$site-check.txt" || { cat "$OUT/results/$site-check.txt"; exit 1; }
  for split in $SPLITS; do
    f="$OUT/results/$site-baselines-$split.json"
    [[ -f "$f" ]] || "$BIN" eval --data "$data" --baselines --split "$split" --json-out "$f" > /dev/null
  done
  for seed in $SEEDS; do
    mkdir -p "$OUT/seed-$seed/models" "$OUT/seed-$seed/results"
    for method in $METHODS; do
      attention=point
      case $method in
        atloc)        args=(--variant atloc) ;;
        pointloc)     args=(--variant pointloc) ;;
        pointloc-channel) args=(--variant pointloc); attention=channel ;;
        concat)       args=(--variant concat) ;;
        fusionloc-ln) args=(--variant fusionloc --norm ln) ;;
        fusionloc-bn) args=(--variant fusionloc --norm bn) ;;
        *) echo "unknown method $method" >&2; exit 2 ;;
      esac
      model="$OUT/seed-$seed/models/$site-$method.safetensors"
      if [[ ! -f "$model" ]]; then
        echo "== $site $method seed $seed"
        start=$(date +%s)
        FUSIONLOC_LOG=${FUSIONLOC_LOG:-warn} "$BIN" train --data "$data" "${args[@]}" \
          --backbone "$BACKBONE" --image-size "$IMAGE_SIZE" --points "$POINTS" \
          --d-img "$D" --d-scan "$D" --heads "$HEADS" --layers "$LAYERS" \
          --epochs "$EPOCHS" --batch "$BATCH" --lr "$LR" --weight-decay "$WD" \
          --seed "$seed" --eval-every 0 --device "$DEVICE" --quiet "${extra[@]}" \
          --scan-attention "$attention" --loss-reduction sum --out "$model"
        echo "$site $method: $(( $(date +%s) - start )) s" >> "$OUT/seed-$seed/times.txt"
      fi
      for split in $SPLITS; do
        f="$OUT/seed-$seed/results/$site-$method-$split.json"
        # --no-calibrate: the model file stays as trained whichever split is evaluated.
        [[ -f "$f" ]] || "$BIN" eval --data "$data" --model "$model" --split "$split" \
          --no-calibrate --json-out "$f" --device "$DEVICE" > /dev/null
      done
    done
  done
done

# mean ± sd over the values on stdin (one per line); sd is the sample sd (n-1).
stats() {
  awk '{ v[NR] = $1; s += $1 } END {
    if (NR == 0) { print "n/a"; exit }
    m = s / NR; q = 0; for (i = 1; i <= NR; i++) q += (v[i] - m) ^ 2
    sd = NR > 1 ? sqrt(q / (NR - 1)) : 0
    printf "%s %s\n", m, sd }'
}

{
  echo "# Comparison on a world that changes, seeds ${SEEDS:-none}"
  echo
  echo '```'
  cat "$OUT/settings.txt"
  echo '```'
  for site in $SITES; do
    echo
    echo "## $site"
    echo
    echo '```'
    grep '^split' "$OUT/results/$site-check.txt" || true
    echo '```'
    for split in $SPLITS; do
      echo
      echo "### $site, $split"
      echo
      echo "| method | median position | median orientation | mean position | mean orientation |"
      echo "|---|---|---|---|---|"
      for method in $METHODS; do
        files=()
        for seed in $SEEDS; do
          f="$OUT/seed-$seed/results/$site-$method-$split.json"
          [[ -f "$f" ]] && files+=("$f")
        done
        [[ ${#files[@]} -gt 0 ]] || continue
        row="| $method (n=${#files[@]})"
        for key in median_position_m median_orientation_deg mean_position_m mean_orientation_deg; do
          read -r m sd < <(for f in "${files[@]}"; do jq -r ".report.average.$key" "$f"; done | stats)
          case $key in
            *_m) row+=$(printf " | %.2f ± %.2f m" "$m" "$sd") ;;
            *) row+=$(printf " | %.1f ± %.1f°" "$m" "$sd") ;;
          esac
        done
        echo "$row |"
      done
      f="$OUT/results/$site-baselines-$split.json"
      if [[ -f "$f" ]]; then
        jq -r '.baselines | to_entries[] | "\(.key) \(.value.average.median_position_m) \(.value.average.median_orientation_deg) \(.value.average.mean_position_m) \(.value.average.mean_orientation_deg)"' "$f" |
          awk '{ printf "| baseline: %s (no training) | %.2f m | %.1f° | %.2f m | %.1f° |\n", $1, $2, $3, $4, $5 }'
      fi
      # Welch's t of each pair's seed means (|t| > 2.78 ≈ p < 0.05 for 3 + 3 seeds).
      pairs=$(for method in $METHODS; do
        for seed in $SEEDS; do
          f="$OUT/seed-$seed/results/$site-$method-$split.json"
          if [[ -f "$f" ]]; then
            jq -r --arg m "$method" '.report.average | "\($m) \(.median_position_m) \(.median_orientation_deg) \(.mean_position_m) \(.mean_orientation_deg)"' "$f"
          fi
        done
      done | awk -v order="$METHODS" '
        { n[$1]++; for (k = 2; k <= 5; k++) { s[$1, k] += $k; q[$1, k] += $k * $k } }
        END {
          m = split(order, ms, " ")
          for (i = 1; i <= m; i++) for (j = i + 1; j <= m; j++) {
            a = ms[i]; b = ms[j]
            if (n[a] < 2 || n[b] < 2) continue
            row = "| " a " − " b
            for (k = 2; k <= 5; k++) {
              ma = s[a, k] / n[a]; mb = s[b, k] / n[b]
              va = (q[a, k] - n[a] * ma * ma) / (n[a] - 1); vb = (q[b, k] - n[b] * mb * mb) / (n[b] - 1)
              if (va < 0) va = 0; if (vb < 0) vb = 0
              se = sqrt(va / n[a] + vb / n[b]); d = ma - mb
              t = se > 0 ? d / se : 0
              unit = (k == 2 || k == 4) ? " m" : "°"
              mark = (t > 2.78 || t < -2.78) ? " **" : ""
              row = row sprintf(" | %+.2f%s (t %.1f)%s", d, unit, t, mark)
            }
            print row " |"
          }
        }')
      if [[ -n "$pairs" ]]; then
        echo
        echo "| a − b | median position | median orientation | mean position | mean orientation |"
        echo "|---|---|---|---|---|"
        echo "$pairs"
      fi
    done
  done
} > "$OUT/summary.md"
cat "$OUT/summary.md"
