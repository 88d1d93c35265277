#!/usr/bin/env bash
# The ROS 2 path against the protobuf path at the same load (docs/PERFORMANCE.md,
# "ROS 2 path vs protobuf path"): one server with N ROS 2 robots configured,
# then per round N protobuf robots and N ROS 2 robots run at once for 20 s.
# Prints p50 / p95 / mean latency of both fleets per round.
#   cargo build --release && N=5 scripts/ros2-vs-protobuf.sh
set -euo pipefail
BIN=$(realpath "${BIN:-target/release/fusionloc}")
W=${OUT:-/tmp/ros2-vs-protobuf}; rm -rf "$W"; mkdir -p "$W"; cd "$W"
$BIN sim generate --site set01 --scale 0.02 --out set01 > /dev/null 2>&1
$BIN model init --variant fusionloc --backbone small --image-size 64 --points 256 \
    --d-img 128 --d-scan 128 --heads 2 --layers 2 --out m.safetensors > /dev/null
N=${N:-5}
robots=(); for i in $(seq 0 $((N-1))); do robots+=(--ros2-robot robot$i=set01); done
$BIN serve --model set01=m.safetensors --zenoh-listen tcp/127.0.0.1:17548 --no-admin \
    --stats-interval 0 "${robots[@]}" > serve.log 2>&1 &
SP=$!
sleep 3
for round in 1 2 3; do
  $BIN robots --zenoh-connect tcp/127.0.0.1:17548 --data set01 --count $N --duration 20 --ranges m --json > pb$round.json 2> pb$round.err &
  P1=$!
  $BIN robots --ros2 --zenoh-connect tcp/127.0.0.1:17548 --data set01 --count $N --duration 20 --json > ros$round.json 2> ros$round.err
  wait $P1
  python3 - "$round" <<'PY'
import json, sys
r = sys.argv[1]
a = json.load(open(f"pb{r}.json")); b = json.load(open(f"ros{r}.json"))
la, lb = a["latency"], b["latency"]
print(f"round {r}: protobuf {a['ok']}/{a['requests']} ok, p50/p95/mean "
      f"{la['p50_ms']:.1f} / {la['p95_ms']:.1f} / {la['mean_ms']:.1f} ms; ROS 2 "
      f"{b['ok']}/{b['requests']} ok, {lb['p50_ms']:.1f} / {lb['p95_ms']:.1f} / "
      f"{lb['mean_ms']:.1f} ms; difference of the means {lb['mean_ms'] - la['mean_ms']:+.1f} ms")
PY
done
kill -INT $SP; wait $SP || true
