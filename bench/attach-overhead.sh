#!/usr/bin/env bash
# What a monitor and the zenoh bridge cost the loop: the stack alone against the stack with
# the bridge (publishing on 127.0.0.1), a local `trms monitor --json` and a remote
# `trms monitor --zenoh --json` attached, alternated in the same minutes; and the remote
# snapshot's age on arrival. Prints a markdown table; keeps every run under OUT.
#   bench/attach-overhead.sh [SECONDS=30] [ROUNDS=2] [OUT=runs/attach-overhead]
# With WINDOW=W: one run of SECONDS instead, the pollers attached and detached every W seconds
# (a standalone trms-bridge on the run's configuration, and both monitors), and the plant's
# e2e and the chain latency compared window by window (attach-windows.py): adjacent windows
# share the VM's hour, which separate runs minutes apart do not.
#   WINDOW=10 RT=80 bench/attach-overhead.sh 600
# Needs the release binaries (cargo build --release --workspace --bins) and python3 (3.11+).
set -euo pipefail
secs=${1:-30}; rounds=${2:-2}; out=${3:-runs/attach-overhead}
bin=${BIN:-$(cd "$(dirname "$0")/.." && pwd)/target/release}
mkdir -p "$out"
port=$(python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1",0)); print(s.getsockname()[1])')
printf '[stack]\nrt_priority = %s\n' "${RT:-0}" > "$out/alone.toml"
printf '[stack]\nrt_priority = %s\n[bridge]\nenabled = true\nlisten = ["tcp/127.0.0.1:%s"]\n' "${RT:-0}" "$port" > "$out/attached.toml"
pids=()
start_run() { # DIR CONFIG: a realtime sine run in the background ($r), once its services are up
  "$bin/trms" run --scenario sine --mode realtime --duration "$secs" --config "$2" --out "$1" --json > "$1.json" &
  r=$!
  for _ in $(seq 100); do [ -f "$1/pids.json" ] && break; sleep 0.1; done
  sleep 1
}
start_pollers() { # DIR REMOTE_OUT: a local and a remote monitor on the run in DIR
  "$bin/trms" monitor --run "$1" --json > /dev/null 2>&1 & pids+=($!)
  "$bin/trms" monitor --zenoh "tcp/127.0.0.1:$port" --json > "$2" 2>/dev/null & pids+=($!)
}
stop_pollers() { for p in "${pids[@]}"; do kill "$p" 2>/dev/null || true; wait "$p" 2>/dev/null || true; done; pids=(); }
trap 'stop_pollers; [ -n "${r:-}" ] && kill $r 2>/dev/null || true' EXIT
trap 'exit 130' INT TERM
run() { # NAME CONFIG ATTACH
  local d="$out/$1"; rm -rf "$d"
  start_run "$d" "$2"
  [ "$3" = 1 ] && start_pollers "$d" "$d.remote.jsonl"
  wait $r
  stop_pollers
}
ages() { # remote monitor lines (JSON) -> "p50 / p99 / max (N snapshots)"
  python3 -c '
import json, sys
ages = sorted(a for a in (json.loads(l).get("remote", {}).get("age_ms") for f in sys.argv[1:] for l in open(f) if l.strip()) if a is not None)
q = lambda p: ages[min(len(ages) - 1, round(p * (len(ages) - 1)))]
print(f"{q(0.5):.1f} / {q(0.99):.1f} / {ages[-1]:.1f} ({len(ages)} snapshots)" if ages else "-")
' "$@"
}
if [ -n "${WINDOW:-}" ]; then
  # attach-windows.py drops 2 s at each end of a window and counts whole seconds.
  [ "$WINDOW" -ge 7 ] 2>/dev/null || { echo "WINDOW must be a whole number of seconds >= 7" >&2; exit 2; }
  d="$out/windows"; rm -rf "$d" "$d".*
  start_run "$d" "$out/alone.toml"
  # The run's own configuration (its instance, its iceoryx2 prefix), with the bridge on.
  sed '/^\[bridge\]/,/^\[/{s/^enabled = false/enabled = true/;s#^listen = \[\]#listen = ["tcp/127.0.0.1:'"$port"'"]#}' \
    "$d/stack.toml" > "$d.bridge.toml"
  grep -q '^enabled = true' "$d.bridge.toml" || { echo "cannot enable the bridge in $d.bridge.toml" >&2; exit 1; }
  tick() { "$bin/trms" monitor --run "$d" --once --json --gather 0.1 2>/dev/null |
    python3 -c 'import json, sys; print(json.load(sys.stdin)["tick"])' 2>/dev/null; }
  kind=alone n=0
  # A window whose ticks cannot be read (the run has ended, or the one-shot monitor failed)
  # ends the windows: said, and its pollers stopped before the analysis.
  while kill -0 $r 2>/dev/null; do
    t0=$(tick) || { echo "window $n: no tick to start it (the run ended?)" >&2; break; }
    if [ $kind = attached ]; then
      "$bin/trms-bridge" --config "$d.bridge.toml" > /dev/null 2>&1 & pids+=($!)
      start_pollers "$d" "$d.remote-$n.jsonl"
    fi
    sleep "$WINDOW"
    t1=$(tick) || { echo "window $n: no tick to end it (the run ended?)" >&2; stop_pollers; break; }
    stop_pollers
    if [ $kind = attached ] && [ ! -s "$d.remote-$n.jsonl" ]; then
      echo "window $n: the remote monitor saw no snapshot (is the bridge up?)" >&2
    fi
    echo "$kind $t0 $t1" >> "$d.windows"
    echo "window $n: $kind, ticks $t0-$t1" >&2
    n=$((n + 1)); if [ $kind = alone ]; then kind=attached; else kind=alone; fi
  done
  wait $r || true
  for metric in e2e chain; do
    python3 "$(dirname "$0")/attach-windows.py" --metric $metric "$d" "$d.windows"
    echo
  done
  echo "remote snapshot age ms, p50 / p99 / max: $(ages "$d".remote-*.jsonl)"
  exit 0
fi
for i in $(seq "$rounds"); do
  echo "round $i/$rounds: alone" >&2; run "alone-$i" "$out/alone.toml" 0
  echo "round $i/$rounds: attached" >&2; run "attached-$i" "$out/attached.toml" 1
done
echo "| run | e2e p50 us | e2e p99 us | deadline misses | missing commands | remote age p50 / p99 / max ms |"
echo "|---|---|---|---|---|---|"
for i in $(seq "$rounds"); do
  for kind in alone attached; do
    f="$out/$kind-$i.remote.jsonl"
    age=-; [ -f "$f" ] && age=$(ages "$f")
    python3 -c '
import json, sys
s = json.load(open(sys.argv[1])); e = s["latency_us"]["e2e"]
print("| %s | %s | %s | %s | %s | %s |" % (sys.argv[2], e["p50"], e["p99"], s["deadline_misses"], s["plant"]["missing_commands"], sys.argv[3]))
' "$out/$kind-$i.json" "$kind $i" "$age"
  done
done
