#!/usr/bin/env bash
# Peak memory of a server receiving one valid model upload: starts
# `fusionloc serve` on a fresh registry, uploads a default FusionLoc model
# (`fusionloc model init`, about 90 MB) with curl, and prints the server's
# peak RSS (VmHWM) before and after the upload and its RSS afterwards.
#
#   scripts/upload-memory.sh [path/to/fusionloc]   (default: target/debug/fusionloc)
#
# docs/OPERATIONS.md ("Sizing notes") reports what it printed.
set -euo pipefail
bin=${1:-target/debug/fusionloc}
work=$(mktemp -d /tmp/upload-memory.XXXXXX)
trap 'kill "$pid" 2>/dev/null || true; rm -rf "$work"' EXIT
model="$work/model.safetensors"
"$bin" model init --out "$model" >/dev/null
port=$(( 20000 + RANDOM % 20000 ))
zport=$(( 40000 + RANDOM % 20000 ))
FUSIONLOC_ADMIN_TOKEN=secret "$bin" serve --registry "$work/reg" --site cafe \
  --admin-listen "127.0.0.1:$port" --zenoh-listen "tcp/127.0.0.1:$zport" \
  >"$work/serve.log" 2>&1 &
pid=$!
for _ in $(seq 100); do
  curl -s "http://127.0.0.1:$port/healthz" >/dev/null && break
  sleep 0.1
done
kb() { awk -v k="$1" '$1 == k":" {print $2}' "/proc/$pid/status"; }
before=$(kb VmHWM)
code=$(curl -s -o "$work/reply.json" -w '%{http_code}' \
  -H 'authorization: Bearer secret' -H 'content-type: application/octet-stream' \
  --data-binary "@$model" "http://127.0.0.1:$port/v1/sites/cafe/models?activate=true")
size=$(stat -c %s "$model")
printf 'file %.1f MB, upload HTTP %s\n' "$(echo "$size / 1000000" | bc -l)" "$code"
printf 'peak RSS before %.1f MB, after %.1f MB (%.2fx the file above the baseline); RSS after %.1f MB\n' \
  "$(echo "$before / 1000" | bc -l)" "$(echo "$(kb VmHWM) / 1000" | bc -l)" \
  "$(echo "($(kb VmHWM) - $before) * 1000 / $size" | bc -l)" "$(echo "$(kb VmRSS) / 1000" | bc -l)"
