//! `trms bench pingpong`: what zero-copy buys (see `trms_bench::pingpong`): one pair, or with
//! `--table` every transport at 64 B, 4 KiB, 64 KiB and 1 MiB as one Markdown table.

use super::launcher;
use anyhow::Context;
use clap::Args;
use std::path::PathBuf;
use trms_bench::pingpong::{self, PingResult, PingSpec, PAYLOADS};
use trms_contract::stack::{StackConfig, Transport};

#[derive(Args)]
pub struct PingArgs {
    #[arg(long, value_enum, default_value = "iceoryx2")]
    transport: Transport,
    /// Message size, bytes (never below the sample's own size plus one byte).
    #[arg(long, default_value_t = 64)]
    payload: usize,
    /// Seconds of round trips (after a short warm-up).
    #[arg(long, default_value_t = 5.0)]
    duration: f64,
    /// Every transport at 64 B, 4 KiB, 64 KiB and 1 MiB: a Markdown table (and --json: all
    /// results as a JSON array).
    #[arg(long)]
    table: bool,
    #[arg(long)]
    json: bool,
    /// Also write the result(s) as JSON into this file.
    #[arg(long)]
    out: Option<PathBuf>,
}

#[derive(Args)]
pub struct PongArgs {
    #[arg(long)]
    config: PathBuf,
}

pub fn pong(a: PongArgs) -> anyhow::Result<()> {
    let cfg = StackConfig::load(&a.config)?;
    Ok(pingpong::pong(&cfg)?)
}

fn one(
    l: &trms_bench::driver::Launcher,
    t: Transport,
    payload: usize,
    d: f64,
) -> anyhow::Result<PingResult> {
    let spec = PingSpec {
        transport: t,
        payload_bytes: payload,
        duration_s: d,
    };
    pingpong::run(&spec, l).with_context(|| format!("pingpong {} {payload} B", t.name()))
}

pub fn run(a: PingArgs) -> anyhow::Result<()> {
    let l = launcher()?;
    if !a.table {
        let r = one(&l, a.transport, a.payload, a.duration)?;
        if let Some(p) = &a.out {
            std::fs::write(p, serde_json::to_string_pretty(&r)? + "\n")?;
        }
        if a.json {
            println!("{}", serde_json::to_string_pretty(&r)?);
        } else {
            let o = &r.one_way_us;
            println!(
                "{} {} B: one-way p50 {:.2} us, p99 {:.2}, p99.9 {:.2}, max {:.1} ({} samples, {} corrupt)",
                r.transport.name(), r.payload, o.p50, o.p99, o.p999, o.max, o.count, r.corrupt
            );
        }
        return Ok(());
    }
    let bar = indicatif::ProgressBar::new((PAYLOADS.len() * Transport::ALL.len()) as u64);
    let mut all = Vec::new();
    for p in PAYLOADS {
        for t in Transport::ALL {
            bar.set_message(format!("{} {p} B", t.name()));
            all.push(one(&l, t, p, a.duration)?);
            bar.inc(1);
        }
    }
    bar.finish_and_clear();
    if let Some(p) = &a.out {
        std::fs::write(p, serde_json::to_string_pretty(&all)? + "\n")?;
    }
    if a.json {
        println!("{}", serde_json::to_string_pretty(&all)?);
        return Ok(());
    }
    println!("| payload | iceoryx2 p50 / p99 us | uds p50 / p99 us | udp p50 / p99 us | uds / iceoryx2 p50 | udp / iceoryx2 p50 |\n|---|---|---|---|---|---|");
    for p in PAYLOADS {
        let get = |t: Transport| all.iter().find(|r| r.payload == p && r.transport == t);
        let (Some(i), Some(u), Some(d)) = (
            get(Transport::Iceoryx2),
            get(Transport::Uds),
            get(Transport::Udp),
        ) else {
            continue;
        };
        let c = |r: &PingResult| format!("{:.2} / {:.2}", r.one_way_us.p50, r.one_way_us.p99);
        println!(
            "| {} | {} | {} | {} | {:.1}x | {:.1}x |",
            size(p),
            c(i),
            c(u),
            c(d),
            u.one_way_us.p50 / i.one_way_us.p50,
            d.one_way_us.p50 / i.one_way_us.p50
        );
    }
    Ok(())
}

fn size(b: usize) -> String {
    match b {
        b if b >= 1 << 20 => format!("{} MiB", b >> 20),
        b if b >= 1024 => format!("{} KiB", b >> 10),
        b => format!("{b} B"),
    }
}
