//! Turns benchmark results into the Markdown report: the machine, what each variant does,
//! the targets with their measured ratios, the full tables, fan-out and rate sections, the
//! plots and the criterion micro-benchmarks. Pure: results in, text out.

use crate::driver::LoopResult;
use std::fmt::Write;
use std::path::Path;
use trms_contract::stack::{Transport, Wait};
use trms_contract::topic::Topic;

/// The machine a report was measured on.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct Machine {
    pub cpu: String,
    pub cores: usize,
    pub kernel: String,
    pub date_utc: String,
}

impl Machine {
    pub fn here() -> Self {
        let cpu = std::fs::read_to_string("/proc/cpuinfo")
            .ok()
            .and_then(|t| {
                t.lines()
                    .find(|l| l.starts_with("model name"))
                    .and_then(|l| l.split(':').nth(1))
                    .map(|s| s.trim().to_string())
            })
            .unwrap_or_else(|| std::env::consts::ARCH.to_string());
        let kernel = std::fs::read_to_string("/proc/sys/kernel/osrelease")
            .map(|s| s.trim().to_string())
            .unwrap_or_default();
        let date_utc = std::process::Command::new("date")
            .args(["-u", "+%Y-%m-%d %H:%M UTC"])
            .output()
            .ok()
            .map(|o| String::from_utf8_lossy(&o.stdout).trim().to_string())
            .unwrap_or_default();
        Self {
            cpu,
            cores: std::thread::available_parallelism().map_or(1, |n| n.get()),
            kernel,
            date_utc,
        }
    }
}

/// A criterion result found under `target/criterion`.
#[derive(Debug, Clone)]
pub struct MicroBench {
    pub name: String,
    pub median_ns: f64,
}

/// Reads the medians of the last `cargo bench -p trms-bench` run, if any.
pub fn criterion_results(dir: &Path) -> Vec<MicroBench> {
    let mut out = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        let Ok(rd) = std::fs::read_dir(&d) else {
            continue;
        };
        for e in rd.flatten() {
            let p = e.path();
            if p.is_dir() {
                if p.file_name().is_some_and(|n| n == "new") {
                    let est = std::fs::read_to_string(p.join("estimates.json")).ok();
                    let bm = std::fs::read_to_string(p.join("benchmark.json")).ok();
                    if let (Some(est), Some(bm)) = (est, bm) {
                        let est: serde_json::Value = serde_json::from_str(&est).unwrap_or_default();
                        let bm: serde_json::Value = serde_json::from_str(&bm).unwrap_or_default();
                        if let (Some(m), Some(n)) = (
                            est["median"]["point_estimate"].as_f64(),
                            bm["full_id"].as_str(),
                        ) {
                            out.push(MicroBench {
                                name: n.to_string(),
                                median_ns: m,
                            });
                        }
                    }
                } else if p.file_name().is_some_and(|n| n != "report" && n != "base") {
                    stack.push(p);
                }
            }
        }
    }
    out.sort_by(|a, b| a.name.cmp(&b.name));
    out
}

/// What each variant does (the report's legend, also printed by `trms bench loop`).
pub const VARIANTS: &str = "\
- **iceoryx2**: publish-subscribe in shared memory, the sample as the typed user header and the \
padding as the payload slice; the sender builds the message in the loaned slot (no copy), the \
receiver reads it in place; an iceoryx2 event wakes the loop's receiver (iceoryx2 sends no second \
notification while one is unconsumed, and a receiver that polls leaves it so). Passive \
subscribers have no listener: they are never woken.
- **uds**: Unix domain datagram sockets, one connected socket per receiver; the message is built \
once in a pre-allocated buffer and copied into the kernel once per receiver, and out once on \
receive. Non-blocking sends: a full queue drops that delivery, it never stalls the loop.
- **udp**: as uds, over 127.0.0.1; messages over 65,000 bytes travel as several datagrams, \
each with an 8-byte chunk header gathered by `sendmsg` (no extra copy).
- **block**: sleep in the kernel until woken (iceoryx2 listener wait; one blocking `recv` with a \
receive timeout). The plant sleeps on the timer until each tick.
- **spin**: busy-poll the input without sleeping (a `recv(MSG_DONTWAIT)` per poll for sockets, a \
shared-memory check for iceoryx2); the plant busy-waits for its tick. Burns a core per stage.
- **hybrid**: busy-poll for `spin_us` (50 us), then block.
- **timed**: time-triggered. The plant sleeps until its tick minus its timer's learned lateness, \
then busy-waits to the exact tick; each stage sleeps until just before its input is due (learned \
from the senders' publish stamps, never from its own wake-ups), busy-polls at most 150 us, then \
falls back to blocking. Only as many waits busy-poll as there are cores (on 2 cores: the plant's \
tick and the observer's input; the controller and the plant's command wait block), because a \
spinner sharing a core with the stage doing the work delays it.
- Every cell runs the stack's own services (`trms-plant`, `trms-observer`, `trms-controller`: \
the same stage loop, safety gate and step functions as `trms run`, without the logger) on the \
stack's `#[repr(C)]` samples, padded to the payload size; the padding is rewritten for every \
message. Passive subscribers (separate processes) subscribe to all three topics and drain them \
once a millisecond.
- e2e = tick schedule to command received by the plant; hop = sender's publish call to the \
receiver holding the sample; send = inside the publish call. Commands that miss their tick are \
still recorded in e2e (never applied); a deadline miss is a tick whose command did not arrive \
within the period.";

fn us(x: f64) -> String {
    if x >= 100.0 {
        format!("{x:.0}")
    } else if x >= 10.0 {
        format!("{x:.1}")
    } else {
        format!("{x:.2}")
    }
}

fn size(b: usize) -> String {
    if b >= 1024 && b.is_multiple_of(1024) {
        format!("{} KiB", b / 1024)
    } else {
        format!("{b} B")
    }
}

fn find(
    cells: &[LoopResult],
    t: Transport,
    w: Wait,
    payload: usize,
    subs: usize,
    rate: f64,
) -> Option<&LoopResult> {
    cells.iter().find(|c| {
        c.transport == t
            && c.wait == w
            && c.payload_bytes == payload
            && c.extra_subscribers == subs
            && c.rate == rate
    })
}

fn verdict(ok: bool) -> &'static str {
    if ok {
        "**met**"
    } else {
        "**not met**"
    }
}

/// One row of a percentile table.
pub fn table_row(c: &LoopResult) -> String {
    let e = &c.e2e_us;
    let h = |k: Topic| c.hop_us.get(&k).map_or(0.0, |s| s.p50);
    let raw = c.raw_timer_us.map_or("n/a".to_string(), |r| {
        format!("{} / {}", us(r.p50), us(r.p99))
    });
    let fan = if c.extra_subscribers > 0 && c.fanout.expected > 0 {
        format!(
            "{:.1} %",
            100.0 * c.fanout.received as f64 / c.fanout.expected as f64
        )
    } else {
        "-".into()
    };
    format!(
        "| {}/{} | {} | {} | {} | {} | {} / {} / {} | {} | {} / {} | {:.0} % | {} |",
        c.transport.name(),
        c.wait.name(),
        us(e.p50),
        us(e.p99),
        us(e.p999),
        us(e.max),
        us(h(Topic::Measurement)),
        us(h(Topic::Estimate)),
        us(h(Topic::Command)),
        raw,
        c.deadline_misses,
        c.raw_timer_deadline_misses
            .map_or("n/a".into(), |m| m.to_string()),
        100.0 * c.cpu_share,
        fan
    )
}

pub const TABLE_HEADER: &str = "| variant | e2e p50 us | p99 | p99.9 | max | hop p50 m / e / c us | raw timer p50 / p99 us | deadline misses loop / timer | CPU | fan-out delivered |\n|---|---|---|---|---|---|---|---|---|---|";

/// Inputs of the matrix report.
pub struct MatrixReport<'a> {
    pub machine: &'a Machine,
    pub command: &'a str,
    pub cell_duration_s: f64,
    pub cells: &'a [LoopResult],
    /// (caption, file name relative to the report)
    pub plots: &'a [(String, String)],
    pub micro: &'a [MicroBench],
    pub payloads: &'a [usize],
    pub subscribers: &'a [usize],
}

/// The variants at 1 kHz, `payload`, no extra subscribers, fastest first (lowest e2e p50).
/// The first is "the best variant"; whether it also keeps the deadline-miss count of its raw
/// timer is judged separately (the report's target table), not hidden in the choice.
pub fn ranked(cells: &[LoopResult], payload: usize) -> Vec<&LoopResult> {
    let mut v: Vec<&LoopResult> = cells
        .iter()
        .filter(|c| c.payload_bytes == payload && c.extra_subscribers == 0 && c.rate == 1000.0)
        .collect();
    v.sort_by(|a, b| a.e2e_us.p50.total_cmp(&b.e2e_us.p50));
    v
}

pub fn best_variant(cells: &[LoopResult], payload: usize) -> Option<&LoopResult> {
    ranked(cells, payload).into_iter().next()
}

pub fn matrix_markdown(r: &MatrixReport<'_>) -> String {
    let mut s = String::new();
    header(&mut s, r);
    targets(&mut s, r);
    where_the_time_goes(&mut s, r);
    full_tables(&mut s, r);
    fan_out(&mut s, r);
    other_rates(&mut s, r);
    plots_micro_and_reproduce(&mut s, r);
    s
}

/// The title and how the matrix was measured.
fn header(s: &mut String, r: &MatrixReport<'_>) {
    let m = r.machine;
    let _ = writeln!(s, "# Loop latency: transports x waiting strategies\n");
    let _ = writeln!(
        s,
        "Measured {} on {} ({} cores), Linux {}; SCHED_OTHER (no real-time privileges used), \
         timer slack 1 ns, no CPU pinning. Command: `{}`. Each cell ran {} s, then the raw timer \
         (an empty loop of absolute-time sleeps) ran {} s at the same rate, so every figure has \
         its baseline from the same minutes; a discarded warm-up cell runs first. Smallest payload: the stack's samples are 136-160 B, \
         so \"64 B\" means the samples at their natural size.\n",
        m.date_utc, m.cpu, m.cores, m.kernel, r.command, r.cell_duration_s, r.cell_duration_s
    );
    let _ = writeln!(s, "## What each variant does\n\n{VARIANTS}\n");
}

/// The issue's targets, each with its measured figures and a verdict.
fn targets(s: &mut String, r: &MatrixReport<'_>) {
    let cells = r.cells;
    let p_small = r.payloads.first().copied().unwrap_or(64);
    // Targets.
    let _ = writeln!(
        s,
        "## Targets\n\n| target | measured | verdict |\n|---|---|---|"
    );
    let p_big = r.payloads.last().copied().unwrap_or(65536);
    for w in [Wait::Block, Wait::Timed] {
        if let (Some(i), Some(u), Some(d)) = (
            find(cells, Transport::Iceoryx2, w, p_big, 0, 1000.0),
            find(cells, Transport::Uds, w, p_big, 0, 1000.0),
            find(cells, Transport::Udp, w, p_big, 0, 1000.0),
        ) {
            let ru = u.e2e_us.p50 / i.e2e_us.p50;
            let rd = d.e2e_us.p50 / i.e2e_us.p50;
            let _ = writeln!(
                s,
                "| {} payload, {}: iceoryx2 e2e p50 >= 2x lower than uds and udp | iceoryx2 {} us, uds {} us ({ru:.2}x), udp {} us ({rd:.2}x) | {} |",
                size(p_big), w.name(), us(i.e2e_us.p50), us(u.e2e_us.p50), us(d.e2e_us.p50), verdict(ru >= 2.0 && rd >= 2.0)
            );
        }
        if let (Some(i), Some(u), Some(d)) = (
            find(cells, Transport::Iceoryx2, w, p_small, 0, 1000.0),
            find(cells, Transport::Uds, w, p_small, 0, 1000.0),
            find(cells, Transport::Udp, w, p_small, 0, 1000.0),
        ) {
            let best = u.e2e_us.p50.min(d.e2e_us.p50);
            let ratio = i.e2e_us.p50 / best;
            let _ = writeln!(
                s,
                "| {} payload, {}: iceoryx2 e2e p50 within 10 % of the best socket | iceoryx2 {} us vs best socket {} us: {ratio:.2}x | {} |",
                size(p_small), w.name(), us(i.e2e_us.p50), us(best), verdict(ratio <= 1.10)
            );
        }
    }
    if let Some(&subs) = r.subscribers.iter().find(|&&n| n > 0) {
        for &p in r.payloads {
            if let (Some(a), Some(b)) = (
                find(cells, Transport::Iceoryx2, Wait::Block, p, 0, 1000.0),
                find(cells, Transport::Iceoryx2, Wait::Block, p, subs, 1000.0),
            ) {
                let ratio = b.e2e_us.p99 / a.e2e_us.p99;
                let _ = writeln!(
                    s,
                    "| {subs} passive subscribers raise iceoryx2's e2e p99 by <= 10 % ({}, block) | {} -> {} us: {:+.0} % | {} |",
                    size(p), us(a.e2e_us.p99), us(b.e2e_us.p99), 100.0 * (ratio - 1.0), verdict(ratio <= 1.10)
                );
            }
        }
    }
    if let (Some(best), Some(block)) = (
        best_variant(cells, p_small),
        find(cells, Transport::Iceoryx2, Wait::Block, p_small, 0, 1000.0),
    ) {
        let ratio = block.e2e_us.p50 / best.e2e_us.p50;
        let misses_ok = best.deadline_misses <= best.raw_timer_deadline_misses.unwrap_or(0);
        let _ = writeln!(
            s,
            "| best waiting strategy at least halves the blocking chain's e2e p50, no more deadline misses than the raw timer | best {}/{} {} us vs iceoryx2/block {} us: {ratio:.2}x; misses {} vs timer {} | {} |",
            best.transport.name(), best.wait.name(), us(best.e2e_us.p50), us(block.e2e_us.p50),
            best.deadline_misses, best.raw_timer_deadline_misses.unwrap_or(0),
            verdict(ratio >= 2.0 && misses_ok)
        );
    }
    for c in cells.iter().filter(|c| c.rate == 5000.0) {
        let rate = |m: u64, n: u64| if n > 0 { m as f64 / n as f64 } else { 0.0 };
        let lr = rate(c.deadline_misses, c.cycles);
        let tr = rate(
            c.raw_timer_deadline_misses.unwrap_or(0),
            c.raw_timer_us.map_or(0, |t| t.count),
        );
        let _ = writeln!(
            s,
            "| 5 kHz sustained, miss rate <= raw timer's ({}/{}) | {} cycles, {} misses ({:.3} %) vs timer {:.3} % | {} |",
            c.transport.name(), c.wait.name(), c.cycles, c.deadline_misses, 100.0 * lr, 100.0 * tr, verdict(lr <= tr)
        );
    }
    let _ = writeln!(s);
}

/// Where the time goes: the blocking chain's e2e split into wake, send, hop, transfer.
fn where_the_time_goes(s: &mut String, r: &MatrixReport<'_>) {
    let cells = r.cells;
    // Where the time goes.
    let _ = writeln!(
        s,
        "## Where the time goes (block, no extra subscribers, 1 kHz)\n\n\
         Medians, us. `wake` is the plant's timer lateness; `send` the three publish calls \
         (building the message and handing it over: the copy into the kernel for sockets); \
         `hop` the three publish-to-received times, which contain the send, the receiver's \
         wake-up and its copy-out. `transfer` is the same three hops under `timed`, where the \
         receiver is already polling when the sample comes (so no wake-up is in it); \
         `wake-up` = hop(block) - transfer.\n\n\
         | payload | transport | e2e | wake | send | hop | transfer (timed hops) | wake-up |\n|---|---|---|---|---|---|---|---|"
    );
    for &p in r.payloads {
        for t in Transport::ALL {
            let Some(b) = find(cells, t, Wait::Block, p, 0, 1000.0) else {
                continue;
            };
            let sum = |c: &LoopResult, f: &dyn Fn(&LoopResult) -> f64| f(c);
            let send = sum(b, &|c| c.send_us.values().map(|x| x.p50).sum());
            let hop = sum(b, &|c| c.hop_us.values().map(|x| x.p50).sum());
            let transfer = find(cells, t, Wait::Timed, p, 0, 1000.0)
                .map(|c| c.hop_us.values().map(|x| x.p50).sum::<f64>());
            let _ = writeln!(
                s,
                "| {} | {} | {} | {} | {} | {} | {} | {} |",
                size(p),
                t.name(),
                us(b.e2e_us.p50),
                us(b.wake_us.p50),
                us(send),
                us(hop),
                transfer.map_or("-".into(), us),
                transfer.map_or("-".into(), |x| us(hop - x)),
            );
        }
    }
    let _ = writeln!(s);
}

/// Every variant at 1 kHz, one table per payload and fan-out.
fn full_tables(s: &mut String, r: &MatrixReport<'_>) {
    let cells = r.cells;
    // Full tables.
    let _ = writeln!(s, "## All variants at 1 kHz\n");
    for &subs in r.subscribers {
        for &p in r.payloads {
            let rows: Vec<&LoopResult> = cells
                .iter()
                .filter(|c| c.payload_bytes == p && c.extra_subscribers == subs && c.rate == 1000.0)
                .collect();
            if rows.is_empty() {
                continue;
            }
            let _ = writeln!(
                s,
                "### {} payload, {subs} extra passive subscribers\n\n{TABLE_HEADER}",
                size(p)
            );
            for c in rows {
                let _ = writeln!(s, "{}", table_row(c));
            }
            let _ = writeln!(s);
        }
    }
}

/// What extra passive subscribers cost.
fn fan_out(s: &mut String, r: &MatrixReport<'_>) {
    let cells = r.cells;
    // Fan-out.
    if let Some(&subs) = r.subscribers.iter().find(|&&n| n > 0) {
        let _ = writeln!(
            s,
            "## What fan-out costs (block, 1 kHz)\n\n| payload | transport | e2e p50 0 -> {subs} subs | e2e p99 0 -> {subs} subs | send p50 (3 topics) 0 -> {subs} subs | delivered to passive subscribers |\n|---|---|---|---|---|---|"
        );
        for &p in r.payloads {
            for t in Transport::ALL {
                let (Some(a), Some(b)) = (
                    find(cells, t, Wait::Block, p, 0, 1000.0),
                    find(cells, t, Wait::Block, p, subs, 1000.0),
                ) else {
                    continue;
                };
                let send = |c: &LoopResult| c.send_us.values().map(|x| x.p50).sum::<f64>();
                let _ = writeln!(
                    s,
                    "| {} | {} | {} -> {} ({:.2}x) | {} -> {} ({:.2}x) | {} -> {} | {:.1} % (send drops {}, gaps {}) |",
                    size(p),
                    t.name(),
                    us(a.e2e_us.p50), us(b.e2e_us.p50), b.e2e_us.p50 / a.e2e_us.p50,
                    us(a.e2e_us.p99), us(b.e2e_us.p99), b.e2e_us.p99 / a.e2e_us.p99,
                    us(send(a)), us(send(b)),
                    if b.fanout.expected > 0 { 100.0 * b.fanout.received as f64 / b.fanout.expected as f64 } else { 0.0 },
                    b.fanout.send_dropped, b.fanout.lost
                );
            }
        }
        let _ = writeln!(s);
    }
}

/// The rates other than 1 kHz.
fn other_rates(s: &mut String, r: &MatrixReport<'_>) {
    let cells = r.cells;
    let p_small = r.payloads.first().copied().unwrap_or(64);
    // Rates.
    let fast: Vec<&LoopResult> = cells.iter().filter(|c| c.rate != 1000.0).collect();
    if !fast.is_empty() {
        let (head, sep) = TABLE_HEADER.split_once('\n').unwrap_or((TABLE_HEADER, ""));
        let _ = writeln!(
            s,
            "## Other rates ({} payload, no extra subscribers)\n\n| rate {head}\n|---{sep}",
            size(p_small)
        );
        for c in fast {
            let _ = writeln!(s, "| {} Hz {}", c.rate, table_row(c));
        }
        let _ = writeln!(s);
    }
}

/// The percentile plots, the criterion medians and the commands to reproduce.
fn plots_micro_and_reproduce(s: &mut String, r: &MatrixReport<'_>) {
    if !r.plots.is_empty() {
        let _ = writeln!(s, "## Percentile distributions (e2e)\n");
        for (cap, f) in r.plots {
            let _ = writeln!(s, "![{cap}]({f})\n");
        }
    }

    let _ = writeln!(
        s,
        "## Micro-benchmarks of the step functions (criterion, `cargo bench -p trms-bench`)\n"
    );
    if r.micro.is_empty() {
        let _ = writeln!(s, "No criterion results found under `target/criterion`; run `cargo bench -p trms-bench --bench steps` first and re-run the matrix to list them here.\n");
    } else {
        let _ = writeln!(s, "From the last criterion run on this machine (`target/criterion`).\n\n| benchmark | median |\n|---|---|");
        for b in r.micro {
            let v = if b.median_ns >= 1e6 {
                format!("{:.2} ms", b.median_ns / 1e6)
            } else if b.median_ns >= 1e3 {
                format!("{:.2} us", b.median_ns / 1e3)
            } else {
                format!("{:.1} ns", b.median_ns)
            };
            let _ = writeln!(s, "| {} | {v} |", b.name);
        }
        let _ = writeln!(s);
    }
    let _ = writeln!(
        s,
        "## Reproduce\n\n```\ncargo build --release --workspace --bins\ntarget/release/trms bench matrix --out runs/bench-matrix            # full matrix\ntarget/release/trms bench matrix --quick --out runs/bench-quick      # under two minutes\ntarget/release/trms bench matrix --resume --out runs/bench-matrix   # continue an interrupted one\ntarget/release/trms bench loop --transport uds --wait timed --payload 4096 --duration 10\ncargo bench -p trms-bench --bench steps                              # micro-benchmarks\n```"
    );
}
