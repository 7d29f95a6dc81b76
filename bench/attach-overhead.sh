#!/usr/bin/env bash
# What a monitor and the zenoh bridge cost the loop: the stack alone against the stack with
# the bridge (publishing on 127.0.0.1), a local `trms monitor --json` and a remote
# `trms monitor --zenoh --json` attached, alternated in the same minutes; and the remote
# snapshot's age on arrival. Prints a markdown table; keeps every run under OUT.
#   bench/attach-overhead.sh [SECONDS=30] [ROUNDS=2] [OUT=runs/attach-overhead]
# Needs the release binaries (cargo build --release --workspace --bins) and python3.
set -euo pipefail
secs=${1:-30}; rounds=${2:-2}; out=${3:-runs/attach-overhead}
bin=${BIN:-$(cd "$(dirname "$0")/.." && pwd)/target/release}
mkdir -p "$out"
port=$(python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1",0)); print(s.getsockname()[1])')
printf '[stack]\nrt_priority = %s\n' "${RT:-0}" > "$out/alone.toml"
printf '[stack]\nrt_priority = %s\n[bridge]\nenabled = true\nlisten = ["tcp/127.0.0.1:%s"]\n' "${RT:-0}" "$port" > "$out/attached.toml"
run() { # NAME CONFIG ATTACH
  local d="$out/$1"; rm -rf "$d"
  "$bin/trms" run --scenario sine --mode realtime --duration "$secs" --config "$2" --out "$d" --json > "$d.json" &
  local r=$! pids=()
  if [ "$3" = 1 ]; then
    for _ in $(seq 100); do [ -f "$d/pids.json" ] && break; sleep 0.1; done
    sleep 1
    "$bin/trms" monitor --run "$d" --json > "$d.local.jsonl" 2>/dev/null & pids+=($!)
    "$bin/trms" monitor --zenoh "tcp/127.0.0.1:$port" --json > "$d.remote.jsonl" 2>/dev/null & pids+=($!)
  fi
  wait $r
  for p in "${pids[@]}"; do kill "$p" 2>/dev/null || true; wait "$p" 2>/dev/null || true; done
}
for i in $(seq "$rounds"); do
  echo "round $i/$rounds: alone" >&2; run "alone-$i" "$out/alone.toml" 0
  echo "round $i/$rounds: attached" >&2; run "attached-$i" "$out/attached.toml" 1
done
python3 - "$out" "$rounds" <<'PY'
import json, sys, os
out, rounds = sys.argv[1], int(sys.argv[2])
print("| run | e2e p50 us | e2e p99 us | deadline misses | missing commands | remote age p50 / p99 / max ms |")
print("|---|---|---|---|---|---|")
for i in range(1, rounds + 1):
    for kind in ("alone", "attached"):
        s = json.load(open(f"{out}/{kind}-{i}.json"))
        e = s["latency_us"]["e2e"]
        age = "-"
        f = f"{out}/{kind}-{i}.remote.jsonl"
        if os.path.exists(f):
            ages = sorted(json.loads(l).get("remote", {}).get("age_ms") for l in open(f) if l.strip())
            ages = [a for a in ages if a is not None]
            if ages:
                q = lambda p: ages[min(len(ages) - 1, round(p * (len(ages) - 1)))]
                age = f"{q(0.5):.1f} / {q(0.99):.1f} / {ages[-1]:.1f} ({len(ages)} snapshots)"
        print(f'| {kind} {i} | {e["p50"]} | {e["p99"]} | {s["deadline_misses"]} | {s["plant"]["missing_commands"]} | {age} |')
PY
