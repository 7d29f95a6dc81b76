#!/usr/bin/env bash
# Second safe-state episodes after a restart, counted: N controller kills (SIGKILL, 3 s apart)
# in one realtime run at SCHED_FIFO ${RT:-80}; prints how many restarts were followed by a
# second safe-state episode within 100 ticks of the plant leaving the first, and the steal
# time the hypervisor reported over the run (/proc/stat).
#   KILL=0   the same run without the kills (the baseline: episodes no restart explains).
#   PERF=1   also `perf sched record -a` of the run, reduced to the whole-guest silences: gaps
#            of more than 1.5 ms with no scheduler event on any vCPU (not even the plant's
#            1 kHz wake-up), i.e. the guest was not running. The raw trace is deleted.
#   STRACE=1 also `strace -f -T -tt` of the plant into OUT_DIR/plant.strace (what its loop
#            thread does when a peer restarts; strace slows every system call, so count
#            episodes without it).
#   controller-kills.sh BIN_DIR OUT_DIR [N=50]       e.g. STRACE=1 RT=0 ... OUT 5
set -euo pipefail
bin=$1; out=$2; n=${3:-50}
mkdir -p "$out"; rm -rf "$out/run" "$out/kills.txt"
printf "[stack]\nrt_priority = ${RT:-80}\n" > "$out/rt.toml"
grep '^cpu ' /proc/stat > "$out/stat0.txt"
pp=
if [ "${PERF:-0}" = 1 ]; then
  perf sched record -a -o "$out/perf.data" -- sleep $((3 * n + 9)) > "$out/perf.log" 2>&1 & pp=$!
  sleep 1
fi
"$bin/trms" run --scenario stabilize --mode realtime --duration $((3 * n + 6)) --config "$out/rt.toml" --out "$out/run" --json > "$out/summary.json" &
run=$!
for _ in $(seq 100); do [ -f "$out/run/pids.json" ] && break; sleep 0.1; done
st=
if [ "${STRACE:-0}" = 1 ]; then
  plant=$(python3 -c "import json; print(json.load(open('$out/run/pids.json'))['plant'])")
  strace -f -T -tt -o "$out/plant.strace" -p "$plant" & st=$!
fi
sleep 3
for i in $(seq "$n"); do
  [ "${KILL:-1}" = 1 ] && "$bin/trms" inject kill controller --run "$out/run" >/dev/null
  sleep 3
done
wait $run || true
[ -n "$st" ] && { kill "$st" 2>/dev/null || true; wait "$st" 2>/dev/null || true; }
grep '^cpu ' /proc/stat > "$out/stat1.txt"
if [ -n "$pp" ]; then
  wait "$pp" || true
  perf sched timehist -i "$out/perf.data" -w 2>/dev/null | awk 'NR > 3 { print $1 }' > "$out/events.txt"
  rm -f "$out/perf.data"
fi
python3 - "$out" "$n" <<'PY'
import json, os, sys
out, n = sys.argv[1], int(sys.argv[2])
d = json.load(open(f"{out}/summary.json"))
eps = sorted(d["faults"]["per_episode"], key=lambda e: e["entry_tick"])
second = [b for a, b in zip(eps, eps[1:]) if a["exit_tick"] is not None and b["entry_tick"] - a["exit_tick"] <= 100]
cpu = lambda f: [int(x) for x in open(f).read().split()[1:]]
steal_ms = (cpu(f"{out}/stat1.txt")[7] - cpu(f"{out}/stat0.txt")[7]) * 1000 // os.sysconf("SC_CLK_TCK")
r = {"kills": d["faults"]["restarts"]["controller"], "episodes": len(eps), "second_episodes": len(second),
     "second_at": [(b["entry_tick"], b["entry_tick"] - max(e["exit_tick"] for e in eps if e["exit_tick"] is not None and e["exit_tick"] <= b["entry_tick"])) for b in second],
     "steal_ms": steal_ms, "fifo_priority": d["fifo_priority"], "max_detection": d["faults"]["max_detection_ticks"]}
if os.path.exists(f"{out}/events.txt"):
    ts = sorted(float(x) for x in open(f"{out}/events.txt") if x.strip())
    # The run's steady part: from 4 s after the trace began to 3 N s later.
    lo, hi = ts[0] + 4, ts[0] + 4 + 3 * max(n, 1)
    gaps = [b - a for a, b in zip(ts, ts[1:]) if lo < a < hi and b - a > 0.0015]
    r["silences_over_1.5ms"] = len(gaps)
    r["silences_over_3ms"] = sum(g > 0.003 for g in gaps)
    r["longest_silence_ms"] = round(max(gaps, default=0) * 1e3, 2)
print(json.dumps(r))
PY
