#!/usr/bin/env bash
# What the plant's loop thread does around a controller restart.
# A realtime stack (SCHED_FIFO 80), strace -f -T -tt on the plant, N controller kills 4 s apart.
set -euo pipefail
bin=${BIN:-$(cd "$(dirname "$0")/.." && pwd)/target/release}
out=${1:-runs/restart-trace}
n=${N:-5}
mkdir -p "$out"; rm -rf "$out/run"
printf "[stack]\nrt_priority = ${RT:-80}\n" > "$out/rt.toml"
"$bin/trms" run --scenario stabilize --mode realtime --duration $((4 * n + 8)) --config "$out/rt.toml" --out "$out/run" --json > "$out/summary.json" &
run=$!
for _ in $(seq 100); do [ -f "$out/run/pids.json" ] && break; sleep 0.1; done
sleep 1
plant=$(python3 -c "import json;print(json.load(open('$out/run/pids.json'))['plant'])")
strace -f -T -tt -o "$out/plant.strace" -p "$plant" &
st=$!
sleep 2
for i in $(seq "$n"); do
  date +%T.%N > "$out/kill-$i.time"
  "$bin/trms" inject kill controller --run "$out/run"
  sleep 4
done
wait $run || true
kill $st 2>/dev/null || true
wait $st 2>/dev/null || true
echo "done: $out"
