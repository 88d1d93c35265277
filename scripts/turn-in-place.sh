#!/usr/bin/env bash
# What a model makes of a robot turning in place (issue 34, PointLoc's
# heading): renders the reference-day view (no noise) of SITE at each of
# POSITIONS for headings 0, STEP, ..., 360-STEP degrees (`sim render`),
# predicts with each of MODELS (`fusionloc predict`) and prints, per model,
# every prediction and the median heading and position errors. A scan branch
# that sees the robot's frame gives a predicted heading that turns with the
# robot; one that does not gives about the same heading at every turn.
#   MODELS="pointloc.safetensors fusionloc.safetensors" scripts/turn-in-place.sh
set -euo pipefail
BIN=${BIN:-target/release/fusionloc}
SITE=${SITE:-set01}
POSITIONS=${POSITIONS:-"7.0,3.5 5.0,5.0 10.5,6.5"}
STEP=${STEP:-30}
MODELS=${MODELS:?set MODELS to the model files}
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
for m in $MODELS; do
  echo "== $m"
  echo "x,y,yaw_deg,pred_x,pred_y,pred_yaw_deg,heading_err_deg,position_err_m"
  for p in $POSITIONS; do
    x=${p%,*}; y=${p#*,}
    for ((yaw = 0; yaw < 360; yaw += STEP)); do
      "$BIN" sim render --site "$SITE" --x "$x" --y "$y" --yaw-deg "$yaw" --no-noise --out "$tmp/f.png" > /dev/null
      FUSIONLOC_LOG=error "$BIN" predict --model "$m" --image "$tmp/f.png" --scan "$tmp/f.csv" 2>/dev/null |
        jq -r --argjson x "$x" --argjson y "$y" --argjson yaw "$yaw" '
          (.theta * 180 / 3.141592653589793) as $py
          | ($py - $yaw) as $r | ($r - 360 * (($r + 180) / 360 | floor)) as $d
          | "\($x),\($y),\($yaw),\(.x*1000|round/1000),\(.y*1000|round/1000),\($py*10|round/10),\(($d|fabs)*10|round/10),\(((.x-$x)*(.x-$x)+(.y-$y)*(.y-$y))|sqrt*1000|round/1000)"'
    done
  done | tee "$tmp/rows.csv"
  med() { cut -d, -f"$1" "$tmp/rows.csv" | sort -g | awk '{ v[NR] = $1 } END { print (NR % 2 ? v[(NR + 1) / 2] : (v[NR / 2] + v[NR / 2 + 1]) / 2) }'; }
  echo "median heading error $(med 7) deg, median position error $(med 8) m over $(wc -l < "$tmp/rows.csv") poses"
done
