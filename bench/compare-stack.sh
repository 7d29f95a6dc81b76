#!/usr/bin/env bash
# Measures, in the same minutes on this machine, the full stack against its baseline: the
# loop's three hops alone (`trms bench loop`: iceoryx2, blocking waits, the same samples and
# step functions, no logger, no health reports, no watchdog), each followed by the raw timer
# for the same duration; then the back-to-back throughput of the bare loop against the stack in
# lockstep mode. Writes JSON files and a Markdown report into OUT.
# Usage: bench/compare-stack.sh [DURATION] [OUT]
set -euo pipefail
cd "$(dirname "$0")/.."
dur=${1:-60}
out=${2:-runs/compare-stack}
mkdir -p "$out"
cargo build --release --workspace --bins >/dev/null 2>&1
bin=target/release
echo "bare loop 1 kHz ${dur}s, then the raw timer ${dur}s ..." >&2
$bin/trms bench loop --transport iceoryx2 --wait block --rate 1000 --duration "$dur" --out "$out/bare-1khz" --json > "$out/bare-1khz.json"
echo "stack realtime 1 kHz ${dur}s ..." >&2
$bin/trms run --scenario sine --mode realtime --duration "$dur" --out "$out/stack-realtime" --json > "$out/stack-realtime.json"
echo "bare loop back-to-back 10 s ..." >&2
$bin/trms bench loop --transport iceoryx2 --wait block --rate 0 --duration 10 --out "$out/bare-b2b" --json > "$out/bare-b2b.json"
echo "stack lockstep 50 s simulated ..." >&2
$bin/trms run --scenario sine --mode lockstep --duration 50 --out "$out/stack-lockstep" --json > "$out/stack-lockstep.json"
python3 - "$out" <<'PY'
import json, sys, os, platform
o = sys.argv[1]
J = lambda n: json.load(open(os.path.join(o, n)))
b, s, bb, sl = J("bare-1khz.json"), J("stack-realtime.json"), J("bare-b2b.json"), J("stack-lockstep.json")
se = s["latency_us"]["e2e"]; be = b["e2e_us"]; tw = b["raw_timer_us"]
lines = []
lines.append(f"# Stack against the bare loop (measured {os.popen('date -u +%Y-%m-%dT%H:%MZ').read().strip()})\n")
lines.append(f"Machine: {platform.machine()}, {os.cpu_count()} cores, kernel {platform.release()}; SCHED_OTHER, timer slack 1 ns.\n")
lines.append("| 1 kHz, same minutes | p50 us | p99 us | p99.9 us | max us | deadline misses (1 ms) |")
lines.append("|---|---|---|---|---|---|")
lines.append(f"| raw timer wake-up lateness | {tw['p50']:.1f} | {tw['p99']:.1f} | {tw['p999']:.1f} | {tw['max']:.1f} | {b['raw_timer_deadline_misses']} late > 1 ms |")
lines.append(f"| bare loop end-to-end | {be['p50']:.1f} | {be['p99']:.1f} | {be['p999']:.1f} | {be['max']:.1f} | {b['deadline_misses']} commands missed |")
lines.append(f"| stack end-to-end | {se['p50']:.1f} | {se['p99']:.1f} | {se['p999']:.1f} | {se['max']:.1f} | {s['deadline_misses']} (missing commands {s['plant']['missing_commands']}) |")
w = s["latency_us"]["wake"]
lines.append(f"| stack plant wake-up | {w['p50']:.1f} | {w['p99']:.1f} | {w['p999']:.1f} | {w['max']:.1f} | |")
for k in ["observer_compute", "levant_compute", "controller_compute"]:
    c = s["latency_us"][k]
    lines.append(f"| stack {k.replace('_',' ')} | {c['p50']:.2f} | {c['p99']:.2f} | {c['p999']:.2f} | {c['max']:.1f} | |")
lines.append("")
lines.append(f"- e2e p50 ratio stack/bare: **{se['p50']/be['p50']:.2f}** (target <= 1.25); p99 ratio **{se['p99']/be['p99']:.2f}** (target <= 1.5).")
lines.append(f"- stack deadline misses {s['deadline_misses']} vs raw-timer wake-ups later than 1 ms {b['raw_timer_deadline_misses']}.")
thr = sl["cycles_per_s"]
lines.append(f"- lockstep throughput with the logger: {thr:.0f} cycles/s (plant loop) vs bare back-to-back {bb['cycles_per_s']:.0f} cycles/s: **{thr/bb['cycles_per_s']*100:.0f} %** (target >= 90 %).")
lines.append(f"- logger: received {s['logger']['received']}, missed {s['logger']['missed']}.")
open(os.path.join(o, "report.md"), "w").write("\n".join(lines) + "\n")
print("\n".join(lines))
PY
