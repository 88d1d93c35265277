#!/usr/bin/env bash
# Fleet throughput of 1, 2 and 3 sharded servers (`serve --shard --replicas 2`)
# behind a `fusionloc router`, all on this machine, with one robots process per
# site. Numbers for docs/PERFORMANCE.md ("Sharded servers").
#   BIN=target/release/fusionloc scripts/shard-throughput.sh
# SERVERS="1 2 3" SITES=6 ROBOTS=4 RATE=5 DURATION=20 override the run;
# KILL_AFTER=S sends SIGKILL to the last server S seconds into each run with
# 2 or more servers (failover under load, robots with --retry $RETRY).
set -euo pipefail
BIN=${BIN:-target/release/fusionloc}
OUT=${OUT:-/tmp/fusionloc-shard}
SERVERS=${SERVERS:-1 2 3}
SITES=${SITES:-6}
ROBOTS=${ROBOTS:-4}        # per site
RATE=${RATE:-5}            # requests/s per robot
DURATION=${DURATION:-20}   # seconds per run
KILL_AFTER=${KILL_AFTER:-}
RETRY=${RETRY:-2}
export FUSIONLOC_LOG=${FUSIONLOC_LOG:-warn}
mkdir -p "$OUT"
data="$OUT/set01"
model="$OUT/model.safetensors"
[[ -f "$data/site.toml" ]] || "$BIN" sim generate --site set01 --seed 0 --stride 20 --out "$data" >/dev/null
# The CPU-sized FusionLoc of README.md (untrained: throughput does not depend on the weights).
[[ -f "$model" ]] || "$BIN" model init --backbone small --image-size 64 --points 128 \
  --d-img 128 --d-scan 128 --layers 2 --out "$model" >/dev/null

pids=()
cleanup() { for p in "${pids[@]}"; do kill "$p" 2>/dev/null || true; done; wait 2>/dev/null || true; }
trap cleanup EXIT

port() { python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1",0)); print(s.getsockname()[1])'; }

for n in $SERVERS; do
  reg="$OUT/registry-$n"; rm -rf "$reg"
  router="tcp/127.0.0.1:$(port)"
  "$BIN" router --listen "$router" 2>"$OUT/router-$n.log" & pids+=($!)
  sleep 1
  admin=()
  for i in $(seq 1 "$n"); do
    a="127.0.0.1:$(port)"; admin+=("$a")
    "$BIN" serve --shard --replicas 2 --server-id "s$i" --zenoh-connect "$router" \
      --admin-listen "$a" --registry "$reg" --stats-interval 0 2>"$OUT/serve-$n-$i.log" & pids+=($!)
    last=$!
  done
  for _ in $(seq 1 100); do curl -sf "http://${admin[0]}/healthz" >/dev/null && break; sleep 0.1; done
  for k in $(seq 0 $((SITES - 1))); do
    "$BIN" models --server "http://${admin[0]}" upload --site "site-$k" --activate --force "$model" >/dev/null
  done
  sleep 2   # the owners load the announced sites
  jobs=()
  for k in $(seq 0 $((SITES - 1))); do
    "$BIN" robots --zenoh-connect "$router" --data "$data" --site "site-$k" --robot-prefix "r$k-" \
      --count "$ROBOTS" --rate "$RATE" --duration "$DURATION" --retry "$RETRY" --json >"$OUT/robots-$n-$k.json" & jobs+=($!)
  done
  if [[ -n "$KILL_AFTER" && "$n" -ge 2 ]]; then
    sleep "$KILL_AFTER"; kill -9 "$last"; echo "killed server s$n after $KILL_AFTER s" >&2
  fi
  for j in "${jobs[@]}"; do wait "$j" || true; done
  jq -s --arg n "$n" '{servers: ($n|tonumber),
      offered_rps: (map(.robots * .rate_hz) | add),
      ok_per_s: (map(.throughput_rps) | add),
      requests: (map(.requests) | add), ok: (map(.ok) | add),
      errors: (map(.errors | to_entries) | add | group_by(.key) | map({(.[0].key): (map(.value) | add)}) | add),
      retries: (map(.retries) | add),
      p50_ms_max: (map(.latency.p50_ms) | max), p99_ms_max: (map(.latency.p99_ms) | max),
      mean_batch: ((map(.mean_batch_size * .ok) | add) / (map(.ok) | add))}' \
    "$OUT"/robots-"$n"-*.json
  curl -sf "http://${admin[0]}/v1/sites" | jq -c 'map({site, served_by})'
  cleanup; pids=()
done
