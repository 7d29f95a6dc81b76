#!/usr/bin/env python3
"""The loop's latency in the windows of one run with the pollers attached and detached.

    attach-windows.py RUN_DIR WINDOWS [RUN_DIR WINDOWS ...] [--metric e2e|chain] [--skip S] [--json]

RUN_DIR holds the logger's `latency-intervals.hlog`: one HdrHistogram per second of ticks of
each latency, ns, tagged `e2e` (command taken by the plant - tick scheduled: the plant's own
end-to-end figure, its deadline) and `chain` (command published - tick scheduled). A run of
an older logger has `chain-intervals.hlog`, the chain only. WINDOWS is a text file of lines
`attached|alone FIRST_TICK LAST_TICK` (written by `attach-overhead.sh` with `WINDOW=W`). Each
second that lies wholly inside a window, less S seconds at each end (default 2: the start of
a zenoh session, a monitor's attach and the one-shot monitor that reads the window's ticks are
bursts that the steady state does not have), counts for the window's kind.

Why windows of one run instead of separate runs: on this VM the median moves by 10-20 %
between runs of the same binaries minutes apart, more than the effect to be shown (5 %).
Adjacent windows of one run share the hour, the run's placement and its caches, so the
difference of a pair is the pollers' and the spread of the pairs says how well it is known.

Stdlib only: the interval log's histograms are HdrHistogram's V2 encoding (base64, zlib if
deflated, zig-zag LEB128 counts, negative counts for runs of zeros).
"""
import argparse
import base64
import json
import math
import os
import random
import statistics
import struct
import sys
import tomllib
import zlib

# The V2 cookies (plain and deflated), as the Rust crate and the Java library write them.
V2 = 0x1C849313
V2_DEFLATE = 0x1C849314


def decode(b64):
    """One histogram of the log: (lowest, significant digits, {bucket index: count})."""
    body = base64.b64decode(b64)
    cookie, length = struct.unpack(">ii", body[:8])
    if cookie == V2_DEFLATE:
        body = zlib.decompress(body[8 : 8 + length])
    cookie, plen, _norm, digits, lowest, _highest, _ratio = struct.unpack(">iiiiqqd", body[:40])
    if cookie != V2:
        raise ValueError(f"not a V2 histogram (cookie {cookie:#x})")
    counts, i, pos, end = {}, 0, 40, 40 + plen
    while pos < end:
        v, shift = 0, 0
        for n in range(9):
            byte = body[pos]
            pos += 1
            v |= (byte if n == 8 else byte & 0x7F) << shift
            shift += 7
            if n == 8 or byte < 0x80:
                break
        v = (v >> 1) ^ -(v & 1)
        if v < 0:
            i += -v
        else:
            if v:
                counts[i] = counts.get(i, 0) + v
            i += 1
    return lowest, digits, counts


class Layout:
    """HdrHistogram's bucket layout: the highest value each counts index stands for."""

    def __init__(self, lowest, digits):
        largest_single = 2 * 10**digits
        self.sub_count = 2 ** math.ceil(math.log2(largest_single))
        self.half_mag = int(math.log2(self.sub_count)) - 1
        self.half = self.sub_count // 2
        self.unit = int(math.floor(math.log2(lowest)))

    def highest(self, i):
        b = (i >> self.half_mag) - 1
        s = (i & (self.half - 1)) + self.half
        if b < 0:
            s -= self.half
            b = 0
        shift = b + self.unit
        return ((s + 1) << shift) - 1


def read_log(path, metric):
    """{second: (layout, counts)} of the log's histograms tagged `metric`, the second of the
    interval's start tick."""
    seconds = {}
    for line in open(path):
        if line.startswith("#") or line.startswith('"') or not line.strip():
            continue
        fields = line.strip().split(",")
        if fields[0].startswith("Tag="):
            if fields[0] != f"Tag={metric}":
                continue
            fields = fields[1:]
        start, _length, max_ns, b64 = fields[0], fields[1], float(fields[2]), fields[3]
        lowest, digits, counts = decode(b64)
        layout = Layout(lowest, digits)
        # The line's own max is the check on the decoding: the highest bucket must hold it.
        top = max((layout.highest(i) for i in counts), default=0)
        if counts and not max_ns <= top <= max_ns * (1 + 10**-digits) + lowest:
            raise SystemExit(f"{path}: interval at {start} s decodes to max {top}, the log says {max_ns}")
        # A second the logger wrote twice (a measurement that came late across a second's
        # boundary splits it): both halves count.
        sec = int(round(float(start)))
        if sec in seconds:
            layout, counts = merge([seconds[sec], (layout, counts)])
        seconds[sec] = (layout, counts)
    return seconds


def merge(hists):
    total = {}
    layout = None
    for layout, counts in hists:
        for i, c in counts.items():
            total[i] = total.get(i, 0) + c
    return layout, total


def quantile(layout, counts, q):
    n = sum(counts.values())
    if n == 0:
        return float("nan")
    want = max(1, math.ceil(q * n))
    seen = 0
    for i in sorted(counts):
        seen += counts[i]
        if seen >= want:
            return layout.highest(i) / 1000.0
    return float("nan")


def over(layout, counts, us):
    return sum(c for i, c in counts.items() if layout.highest(i) / 1000.0 > us)


def windows_of(path, seconds, rate_hz, skip):
    """[(kind, [the window's whole seconds])], in the file's order."""
    windows = []
    for n, line in enumerate(open(path), 1):
        try:
            kind, first, last = line.split()
            first, last = int(first), int(last)
        except ValueError:
            raise SystemExit(f"{path}:{n}: expected `attached|alone FIRST_TICK LAST_TICK`")
        if kind not in ("alone", "attached"):
            raise SystemExit(f"{path}:{n}: unknown kind {kind!r}")
        first_s = math.ceil(first / rate_hz) + skip
        last_s = math.floor(last / rate_hz) - 1 - skip
        secs = [seconds[s] for s in range(first_s, last_s + 1) if s in seconds]
        if secs:
            windows.append((kind, secs))
    return windows


def kinds(windows):
    """Per kind, the merged seconds of all its windows."""
    stats = {}
    for kind in ("alone", "attached"):
        layout, counts = merge(h for k, secs in windows if k == kind for h in secs)
        if layout is None:
            raise SystemExit(f"no whole second in any {kind} window")
        stats[kind] = {
            "windows": sum(1 for k, _ in windows if k == kind),
            "ticks": sum(counts.values()),
            "p50": quantile(layout, counts, 0.5),
            "p99": quantile(layout, counts, 0.99),
            "over_1ms": over(layout, counts, 1000.0),
        }
    return stats


def late_per_1000(hist):
    """Ticks over 1 ms per 1000 (a window's whole seconds may differ in number)."""
    layout, counts = hist
    return 1000.0 * over(layout, counts, 1000.0) / max(1, sum(counts.values()))


def ratios_of(windows, ratios, late):
    """Each attached window against the alone windows beside it (the geometric mean of the
    one before and the one after, where both are there): a drift over the run cancels."""
    merged = [merge(secs) for _, secs in windows]
    for i, (kind, _) in enumerate(windows):
        if kind != "attached":
            continue
        beside = [merged[j] for j in (i - 1, i + 1) if 0 <= j < len(windows) and windows[j][0] == "alone"]
        if not beside:
            continue
        for q, name in ((0.5, "p50"), (0.99, "p99")):
            alone = [quantile(*b, q) for b in beside]
            ratios[name].append(quantile(*merged[i], q) / math.exp(statistics.fmean(map(math.log, alone))))
        # Late ticks are few and come in the VM's stalls: compared by sign, window by window.
        late.append(late_per_1000(merged[i]) - statistics.fmean(map(late_per_1000, beside)))


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("runs", nargs="+", metavar="RUN_DIR WINDOWS", help="one or more runs, each with its windows file")
    ap.add_argument("--metric", choices=("e2e", "chain"), default="e2e", help="which latency (default: the plant's e2e)")
    ap.add_argument("--skip", type=int, default=2, help="seconds dropped at each window's ends")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args()
    if len(a.runs) % 2:
        ap.error("expected pairs of RUN_DIR WINDOWS")
    every, ratios, late = [], {"p50": [], "p99": []}, []
    for run_dir, windows_file in zip(a.runs[::2], a.runs[1::2]):
        with open(f"{run_dir}/stack.toml", "rb") as f:
            rate_hz = round(tomllib.load(f)["loop"]["rate_hz"])  # as the logger counts
        name = "latency-intervals"
        if not os.path.exists(f"{run_dir}/{name}.hlog"):
            if not os.path.exists(f"{run_dir}/chain-intervals.hlog"):
                raise SystemExit(f"{run_dir}: no latency-intervals.hlog (is it a run directory?)")
            if a.metric != "chain":
                raise SystemExit(f"{run_dir}: a run of an older logger, without the e2e: use --metric chain")
            name = "chain-intervals"
        if os.path.exists(f"{run_dir}/{name}.1.hlog"):
            print(f"warning: {run_dir}: a restarted logger's later segments are not read", file=sys.stderr)
        seconds = read_log(f"{run_dir}/{name}.hlog", a.metric)
        if not seconds:
            raise SystemExit(f"{run_dir}/{name}.hlog has no `{a.metric}` histogram")
        windows = windows_of(windows_file, seconds, rate_hz, a.skip)
        ratios_of(windows, ratios, late)
        every += windows
    stats = kinds(every)
    pairs = {}
    for name, r in ratios.items():
        kept = [x for x in r if x > 0 and math.isfinite(x)]
        logs = [math.log(x) for x in kept]
        if len(logs) >= 2:
            m = statistics.fmean(logs)
            se = statistics.stdev(logs) / math.sqrt(len(logs))
            # The median's interval by resampling the windows (a fixed seed: the same report
            # from the same logs); the VM's stalls give the ratios a heavy tail that pulls the
            # mean, not the median.
            rng = random.Random(0)
            boot = sorted(statistics.median(rng.choices(kept, k=len(kept))) for _ in range(2000))
            pairs[name] = {
                "windows": len(logs),
                "median_ratio": statistics.median(kept),
                "median_ci95": [boot[49], boot[1949]],
                "mean_ratio": math.exp(m),
                "ci95": [math.exp(m - 1.96 * se), math.exp(m + 1.96 * se)],
            }
    late_vs = {
        "more": sum(d > 0 for d in late),
        "fewer": sum(d < 0 for d in late),
        "same": sum(d == 0 for d in late),
        "median_difference": statistics.median(late) if late else None,
    }
    result = {"metric": a.metric, "skip_s": a.skip, "kinds": stats, "ratios": pairs, "late_ticks": late_vs}
    if a.json:
        print(json.dumps(result, indent=1))
        return
    print(f"| windows | count | seconds' ticks | {a.metric} p50 us | {a.metric} p99 us | ticks over 1 ms |")
    print("|---|---|---|---|---|---|")
    for kind, s in stats.items():
        print(f'| {kind} | {s["windows"]} | {s["ticks"]} | {s["p50"]:.1f} | {s["p99"]:.1f} | {s["over_1ms"]} |')
    print()
    print("| attached / alone, each attached window against the alone ones beside it | windows | median (95 % interval) | geometric mean (95 % interval) |")
    print("|---|---|---|---|")
    for name, p in pairs.items():
        (mlo, mhi), (lo, hi) = p["median_ci95"], p["ci95"]
        print(f'| {name} | {p["windows"]} | {p["median_ratio"]:.3f} ({mlo:.3f} - {mhi:.3f}) | {p["mean_ratio"]:.3f} ({lo:.3f} - {hi:.3f}) |')
    print()
    print(
        f"ticks over 1 ms, each attached window against the alone ones beside it: more in {late_vs['more']},"
        f" fewer in {late_vs['fewer']}, as many in {late_vs['same']} (median difference {late_vs['median_difference']:.2f} per 1000 ticks)"
    )


if __name__ == "__main__":
    main()
