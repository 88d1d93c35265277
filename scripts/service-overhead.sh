#!/usr/bin/env bash
# What the service adds to the model's forward pass at the issue-17 load
# (docs/PERFORMANCE.md, "Service overhead"): one `fusionloc serve` per
# binary and round, 4 robots at 1.5 Hz (ROBOTS, RATE) for DURATION s, the
# default model (`fusionloc model init --variant fusionloc`: ResNet-34 at
# 256x256, 1,024 points) unless MODEL_ARGS says otherwise. Binaries alternate
# within each round so they see the same machine. Prints per run the mean /
# p50 / p99 round trip, the server's mean preprocess / queue / forward, the
# overhead (mean round trip - mean forward) and its transport and hand-off
# parts.
#   cargo build --release && BINS="new=target/release/fusionloc" scripts/service-overhead.sh
#   BINS="old=/path/to/old/fusionloc new=target/release/fusionloc" ROUNDS=3 scripts/service-overhead.sh
set -euo pipefail
BINS=${BINS:-new=target/release/fusionloc}
ROUNDS=${ROUNDS:-3}
ROBOTS=${ROBOTS:-4}
RATE=${RATE:-1.5}
DURATION=${DURATION:-30}
MODEL_ARGS=${MODEL_ARGS:---variant fusionloc}
PORT=${PORT:-17649}
W=${OUT:-/tmp/service-overhead}; rm -rf "$W"; mkdir -p "$W"
first=${BINS%% *}; first=$(realpath "${first#*=}")
"$first" sim generate --site set01 --scale 0.02 --out "$W/set01" > /dev/null 2>&1
# shellcheck disable=SC2086
"$first" model init $MODEL_ARGS --out "$W/m.safetensors" > /dev/null
for round in $(seq 1 "$ROUNDS"); do
  for spec in $BINS; do
    name=${spec%%=*}; bin=$(realpath "${spec#*=}")
    "$bin" serve --model set01="$W/m.safetensors" --zenoh-listen tcp/127.0.0.1:$PORT --no-admin \
        --stats-interval 0 > "$W/serve-$name-$round.log" 2>&1 &
    sp=$!
    sleep 3
    "$bin" robots --zenoh-connect tcp/127.0.0.1:$PORT --data "$W/set01" --count "$ROBOTS" \
        --rate "$RATE" --duration "$DURATION" --json > "$W/$name-$round.json" 2> "$W/$name-$round.err"
    kill -INT $sp; wait $sp || true
    python3 - "$W/$name-$round.json" "$name" "$round" "$(cut -d' ' -f1 /proc/loadavg)" <<'PY'
import json, sys
r = json.load(open(sys.argv[1])); l = r["latency"]
print(f"round {sys.argv[3]} {sys.argv[2]:>6} (load {sys.argv[4]}): {r['ok']}/{r['requests']} ok; "
      f"round trip mean / p50 / p99 {l['mean_ms']:.1f} / {l['p50_ms']:.1f} / {l['p99_ms']:.1f} ms; "
      f"preprocess {r['mean_preprocess_ms']:.2f}, queue {r['mean_queue_ms']:.2f}, forward {r['mean_inference_ms']:.1f} ms "
      f"(batch {r['mean_batch_size']:.2f}); overhead {r['service_overhead_ms']:.2f} ms")
# The overhead's parts: transport = robot round trip - the server's
# receipt-to-reply time; hand-offs = that time - preprocess - queue - forward.
s = r["server_latency"]
print(f"    transport {l['mean_ms'] - s['mean_ms']:.2f} ms, hand-offs "
      f"{s['mean_ms'] - r['mean_preprocess_ms'] - r['mean_queue_ms'] - r['mean_inference_ms']:.2f} ms")
PY
  done
done
