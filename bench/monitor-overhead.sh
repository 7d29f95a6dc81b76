#!/usr/bin/env bash
# What the monitor and the bridge cost the loop, and how old a remote snapshot is.
#
#   bench/monitor-overhead.sh [PAIRS] [SECONDS]      (default 3 pairs of 30 s runs)
#
# Alternates realtime `trms run --scenario square` runs without and with (the bridge enabled
# on 127.0.0.1, a local `trms monitor --json` and a remote `trms monitor --zenoh --json`
# attached for the whole run), same minutes, and prints per run the plant's own e2e p50/p99
# and deadline misses (summary.json), then per kind the median of the runs, and the remote
# snapshots' age on arrival (p50/p99/max over every snapshot of the attached runs).
# Needs the release binaries (cargo build --release --workspace --bins).
set -euo pipefail
pairs=${1:-3}
secs=${2:-30}
here=$(cd "$(dirname "$0")/.." && pwd)
trms="$here/target/release/trms"
[ -x "$trms" ] || { echo "build first: cargo build --release --workspace --bins" >&2; exit 1; }
work=$(mktemp -d /tmp/trms-monitor-overhead.XXXXXX)
pids=()
cleanup() { for p in "${pids[@]:-}"; do [ -n "$p" ] && kill "$p" 2>/dev/null || true; done; rm -rf "$work"; }
trap cleanup EXIT
port=$(python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1",0)); print(s.getsockname()[1])')
printf '[bridge]\nenabled = true\nlisten = ["tcp/127.0.0.1:%s"]\n' "$port" > "$work/bridge.toml"
: > "$work/ages"

row() { # kind run_dir
  python3 - "$1" "$2/summary.json" <<'PY'
import json, sys
s = json.load(open(sys.argv[2]))
e = s["latency_us"]["e2e"]
print(f'{sys.argv[1]:<8} e2e p50 {e["p50"]:7.1f} us  p99 {e["p99"]:7.1f} us  max {e["max"]:8.1f} us  misses {s["deadline_misses"]}  missing cmds {s["plant"]["missing_commands"]}')
PY
}

one() { # kind n
  local kind=$1 n=$2 dir="$work/$1-$2"
  if [ "$kind" = without ]; then
    "$trms" run --scenario square --mode realtime --duration "$secs" --out "$dir" --json > /dev/null
  else
    "$trms" run --scenario square --mode realtime --duration "$secs" --out "$dir" \
      --config "$work/bridge.toml" --json > /dev/null &
    local run=$!
    for _ in $(seq 100); do [ -f "$dir/pids.json" ] && break; sleep 0.1; done
    sleep 1
    "$trms" monitor --run "$dir" --json > /dev/null 2>&1 & pids+=($!)
    "$trms" monitor --zenoh "tcp/127.0.0.1:$port" --json > "$dir.remote" 2>/dev/null & pids+=($!)
    wait "$run"
    kill "${pids[@]}" 2>/dev/null || true; wait "${pids[@]}" 2>/dev/null || true; pids=()
    python3 -c 'import json,sys
for l in open(sys.argv[1]):
    try: print(json.loads(l)["remote"]["age_ms"])
    except Exception: pass' "$dir.remote" >> "$work/ages"
  fi
  row "$kind" "$dir" | tee -a "$work/rows"
}

echo "# $(date -u +%Y-%m-%dT%H:%MZ) $(uname -n): $pairs pairs of ${secs} s square runs, alternated"
for i in $(seq "$pairs"); do one without "$i"; one with "$i"; done
python3 - "$work/rows" "$work/ages" <<'PY'
import statistics as st, sys, re
rows = [l.split() for l in open(sys.argv[1])]
for kind in ("without", "with"):
    r = [x for x in rows if x[0] == kind]
    p50 = st.median(float(x[3]) for x in r); p99 = st.median(float(x[6]) for x in r)
    mis = [int(x[12]) for x in r]
    print(f"median {kind:<8} p50 {p50:.1f} us  p99 {p99:.1f} us  misses {mis}")
ages = sorted(float(a) for a in open(sys.argv[2]) if a.strip())
if ages:
    q = lambda p: ages[min(len(ages) - 1, round((len(ages) - 1) * p))]
    print(f"remote snapshot age on arrival: {len(ages)} snapshots, p50 {q(0.5):.2f} ms, p99 {q(0.99):.2f} ms, max {ages[-1]:.2f} ms")
PY
