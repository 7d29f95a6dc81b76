#!/usr/bin/env bash
# Second safe-state episodes after a restart, counted: N controller kills (SIGKILL, 3 s apart)
# in one realtime run at SCHED_FIFO ${RT:-80}; prints how many restarts were followed by a
# second safe-state episode within 100 ticks of the plant leaving the first. With STRACE=1,
# also `strace -f -T -tt` of the plant into OUT_DIR/plant.strace (what its loop thread does
# when a peer restarts; strace slows every system call, so count episodes without it).
#   controller-kills.sh BIN_DIR OUT_DIR [N=50]       e.g. STRACE=1 RT=0 ... OUT 5
set -euo pipefail
bin=$1; out=$2; n=${3:-50}
mkdir -p "$out"; rm -rf "$out/run"
printf "[stack]\nrt_priority = ${RT:-80}\n" > "$out/rt.toml"
"$bin/trms" run --scenario stabilize --mode realtime --duration $((3 * n + 6)) --config "$out/rt.toml" --out "$out/run" --json > "$out/summary.json" &
run=$!
for _ in $(seq 100); do [ -f "$out/run/pids.json" ] && break; sleep 0.1; done
st=
if [ "${STRACE:-0}" = 1 ]; then
  plant=$(python3 -c "import json; print(json.load(open('$out/run/pids.json'))['plant'])")
  strace -f -T -tt -o "$out/plant.strace" -p "$plant" & st=$!
fi
sleep 3
for i in $(seq "$n"); do "$bin/trms" inject kill controller --run "$out/run" >/dev/null; sleep 3; done
wait $run || true
[ -n "$st" ] && { kill "$st" 2>/dev/null || true; wait "$st" 2>/dev/null || true; }
python3 - "$out/summary.json" <<'PY'
import json, sys
d = json.load(open(sys.argv[1]))
eps = sorted(d["faults"]["per_episode"], key=lambda e: e["entry_tick"])
second = [b for a, b in zip(eps, eps[1:]) if a["exit_tick"] is not None and b["entry_tick"] - a["exit_tick"] <= 100]
print(json.dumps({"kills": d["faults"]["restarts"]["controller"], "episodes": len(eps),
  "second_episodes": len(second), "second_at": [(b["entry_tick"], b["entry_tick"] - a_exit) for b, a_exit in
  [(b, max(e["exit_tick"] for e in eps if e["exit_tick"] is not None and e["exit_tick"] <= b["entry_tick"])) for b in second]],
  "fifo_priority": d["fifo_priority"], "max_detection": d["faults"]["max_detection_ticks"]}))
PY
