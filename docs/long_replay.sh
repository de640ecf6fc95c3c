#!/usr/bin/env bash
# A long paced replay of the demo, as the README's long-run rows were measured:
#   docs/long_replay.sh SECONDS OUT_DIR [PORT]
# The engine replays realtime/demo/demo.ogg in a loop for SECONDS to a `syncviolin listen` receiver in
# its own process; OUT_DIR gets the engine's --json-stats (stats.json), the receiver's count
# (listen.log, received.npz) and the engine's resident memory every 30 s (rss.txt, KB).
set -euo pipefail
seconds=${1:?usage: docs/long_replay.sh SECONDS OUT_DIR [PORT]}
out=${2:?usage: docs/long_replay.sh SECONDS OUT_DIR [PORT]}
port=${3:-9123}
cd "$(dirname "$0")/.."
mkdir -p "$out"
.venv/bin/syncviolin listen --port "$port" --out "$out/received.npz" --idle 5 --wait 60 > "$out/listen.log" 2>&1 &
listener=$!
sleep 2
.venv/bin/syncviolin replay realtime/demo/demo.ogg --loop --stop-after "$seconds" --osc "127.0.0.1:$port" \
  --json-stats "$out/stats.json" --quiet > "$out/replay.log" 2>&1 &
engine=$!
while kill -0 "$engine" 2>/dev/null; do ps -o rss= -p "$engine" >> "$out/rss.txt" || true; sleep 30; done
wait "$engine"
wait "$listener"
tail -2 "$out/listen.log"
