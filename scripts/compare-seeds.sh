#!/usr/bin/env bash
# The comparison of scripts/compare.sh repeated over several training seeds on
# the same generated sites, summarised as mean ± sample standard deviation over
# the seeds (docs/RESULTS.md). Writes, under $OUT:
#   data/<site>/          the sites, generated once with DATA_SEED
#   seed-<s>/             one scripts/compare.sh run per training seed
#   summary.md            per site: mean ± sd over seeds of the average median /
#                         mean errors, the per-seed values, training time, and
#                         the training-free baselines
#
# Every compare.sh setting passes through the environment, e.g. (issue 19's runs)
#   OUT=/tmp/r19 SEEDS="0 1 2" STRIDE01=5 STRIDE02=25 EPOCHS=25 BATCH=16 POINTS=256 \
#     JITTER=0 EVAL_EVERY=0 scripts/compare-seeds.sh
# Runs whose results exist are skipped, so an interrupted run resumes;
# SUMMARY_ONLY=1 trains nothing and rewrites summary.md from what exists.
set -euo pipefail

OUT=${OUT:-runs/compare-seeds}
SEEDS=${SEEDS:-"0 1 2"}
SITES=${SITES:-"set01 set02"}
METHODS=${METHODS:-"atloc pointloc pointloc-channel concat fusionloc-ln fusionloc-bn"}
export DATA_SEED=${DATA_SEED:-0}
export SITES METHODS

here=$(cd "$(dirname "$0")" && pwd)
if [[ -z "${BIN:-}" && "${SUMMARY_ONLY:-0}" != 1 ]]; then
  cargo build --release --quiet
  BIN=target/release/fusionloc
fi
export BIN

for seed in $SEEDS; do
  [[ "${SUMMARY_ONLY:-0}" == 1 ]] && break
  echo "=== seed $seed"
  DATA="$OUT/data" OUT="$OUT/seed-$seed" SEED=$seed "$here/compare.sh" > "$OUT/seed-$seed.log" 2>&1 || { tail -n 20 "$OUT/seed-$seed.log" >&2; exit 1; }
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
  echo "# Comparison over seeds $SEEDS"
  echo
  echo '```'
  cat "$OUT/seed-$(echo $SEEDS | awk '{print $1}')/settings.txt"
  echo '```'
  echo
  echo "Average over each site's eval sequences of the per-sequence median and mean"
  echo "errors, then mean ± sample sd over the training seeds; the datasets are the"
  echo "same for every seed (simulator seed $DATA_SEED)."
  for site in $SITES; do
    echo
    echo "## $site"
    echo
    echo "| method | median position | median orientation | mean position | mean orientation | median position per seed | training time |"
    echo "|---|---|---|---|---|---|---|"
    for method in $METHODS; do
      files=()
      for seed in $SEEDS; do
        f="$OUT/seed-$seed/results/$site-$method.json"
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
      per_seed=$(for f in "${files[@]}"; do jq -r '.report.average.median_position_m' "$f"; done |
        awk '{ printf "%s%.2f", (NR > 1 ? " / " : ""), $1 }')
      time=$(for seed in $SEEDS; do
          grep -h "^$site $method: " "$OUT/seed-$seed/times.txt" 2>/dev/null || true
        done | awk '{ print $(NF-1) }' | stats | awk '{ if ($1 == "n/a") print "n/a"; else printf "%.0f s", $1 }')
      echo "$row | $per_seed m | $time |"
    done
    f=$(ls "$OUT"/seed-*/results/"$site"-baselines.json 2>/dev/null | head -n 1 || true)
    if [[ -n "$f" ]]; then
      jq -r '.baselines | to_entries[] | "\(.key) \(.value.average.median_position_m) \(.value.average.median_orientation_deg) \(.value.average.mean_position_m) \(.value.average.mean_orientation_deg)"' "$f" |
        awk '{ printf "| baseline: %s (no training) | %.2f m | %.1f° | %.2f m | %.1f° | | |\n", $1, $2, $3, $4, $5 }'
    fi
    # Pairwise differences against the seed spread: Welch's t of the
    # difference of the seed means (|t| > 2.78 is p < 0.05, two-sided, at
    # the ~4 degrees of freedom of 3 + 3 seeds).
    echo
    echo "Differences between methods (row minus column method, mean over seeds) and Welch's t; |t| > 2.78 ≈ p < 0.05 for 3 + 3 seeds:"
    echo
    echo "| a − b | median position | median orientation | mean position | mean orientation |"
    echo "|---|---|---|---|---|"
    for method in $METHODS; do
      for seed in $SEEDS; do
        f="$OUT/seed-$seed/results/$site-$method.json"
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
      }'

  done
} > "$OUT/summary.md"
cat "$OUT/summary.md"
