//! `trms bench loop` and `trms bench matrix`: the loop's latency over iceoryx2, Unix domain
//! sockets and UDP with each waiting strategy, beside the raw timer of the same minutes.
//! The measuring is in `trms-bench`; this module is the command line, the plots and the files.

mod compare;
mod matrix;
mod pingpong;

use crate::plot;
use anyhow::{bail, Context};
use clap::{Args, Subcommand};
use std::path::{Path, PathBuf};
use trms_bench::driver::{run_loop, Launcher, LoopResult};
use trms_bench::spec::LoopSpec;
use trms_contract::stack::{StackConfig, Transport, Wait};
use trms_contract::topic::Topic;

#[derive(Args)]
pub struct BenchArgs {
    #[command(subcommand)]
    what: BenchCommand,
}

#[derive(Subcommand)]
enum BenchCommand {
    /// One variant: the three-hop loop (plant -> observer -> controller -> plant) as separate
    /// processes, then the raw timer for the same duration.
    Loop(LoopArgs),
    /// Every variant: transports x waiting strategies x {0, 8} passive subscribers x payloads
    /// {64 B, 4 KiB, 64 KiB} at 1 kHz, plus 5 kHz for the best variant; one Markdown report.
    Matrix(matrix::MatrixArgs),
    /// One-way latency of handing a message (64 B .. 1 MiB) between two busy-waiting
    /// processes over iceoryx2, Unix sockets or UDP: what zero-copy buys.
    Pingpong(pingpong::PingArgs),
    /// The whole stack against the bare loop for each waiting strategy and real-time
    /// priority, alternated in the same minutes; lockstep throughput. One Markdown report.
    Compare(compare::CompareArgs),
    /// (internal) the answering side of `trms bench pingpong`.
    #[command(hide = true)]
    Pong(pingpong::PongArgs),
    /// (internal) a passive subscriber of a benchmark run.
    #[command(hide = true)]
    Passive(PassiveArgs),
    /// (internal) the raw timer of a benchmark run.
    #[command(hide = true)]
    Timer(TimerArgs),
}

#[derive(Args)]
struct LoopArgs {
    #[arg(long, value_enum, default_value = "iceoryx2")]
    transport: Transport,
    #[arg(long, value_enum, default_value = "block")]
    wait: Wait,
    /// Loop rate in Hz; 0 runs back-to-back (throughput).
    #[arg(long, default_value_t = 1000.0)]
    rate: f64,
    /// Seconds of loop (the raw timer then runs as long again).
    #[arg(long, default_value_t = 10.0)]
    duration: f64,
    /// Passive subscriber processes on every topic.
    #[arg(long, default_value_t = 0)]
    extra_subscribers: usize,
    /// Message size in bytes (never below the sample's own size, 136-160 B).
    #[arg(long, default_value_t = 64)]
    payload: usize,
    /// Busy-poll budget of the hybrid strategy, us.
    #[arg(long, default_value_t = 50)]
    spin_us: u64,
    /// SCHED_FIFO priority of the loop threads (0: SCHED_OTHER; needs the privilege).
    #[arg(long, default_value_t = 0)]
    rt_priority: u8,
    /// Directory for summary.json, the .hgrm files and latency.png
    /// (default runs/bench-loop-<transport>-<wait>-<pid>).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Print the JSON summary on stdout instead of the table.
    #[arg(long)]
    json: bool,
}

#[derive(Args)]
struct PassiveArgs {
    #[arg(long)]
    config: PathBuf,
    #[arg(long)]
    index: usize,
    /// Give up after this many seconds at the latest.
    #[arg(long)]
    max_s: f64,
}

#[derive(Args)]
struct TimerArgs {
    #[arg(long)]
    period_ns: u64,
    #[arg(long)]
    duration: f64,
    #[arg(long, default_value_t = 0)]
    rt_priority: u8,
    #[arg(long)]
    out: PathBuf,
}

pub fn run(a: BenchArgs) -> anyhow::Result<()> {
    match a.what {
        BenchCommand::Loop(l) => bench_loop(l),
        BenchCommand::Matrix(m) => matrix::run(m),
        BenchCommand::Pingpong(p) => pingpong::run(p),
        BenchCommand::Compare(c) => compare::run(c),
        BenchCommand::Pong(p) => pingpong::pong(p),
        BenchCommand::Passive(p) => {
            let cfg = StackConfig::load(&p.config)?;
            Ok(trms_bench::roles::passive(&cfg, p.index, p.max_s)?)
        }
        BenchCommand::Timer(t) => {
            if t.period_ns == 0 || !(t.duration.is_finite() && t.duration > 0.0) {
                bail!("the timer needs a positive period and duration");
            }
            Ok(trms_bench::roles::timer(
                t.period_ns,
                t.duration,
                t.rt_priority,
                &t.out,
            )?)
        }
    }
}

pub fn launcher() -> anyhow::Result<Launcher> {
    let exe = std::env::current_exe().context("own executable path")?;
    let bin_dir = exe.parent().context("executable directory")?.to_path_buf();
    Ok(Launcher {
        trms: exe,
        bin_dir,
        stop: trms_runtime::service::stop_flag(),
    })
}

pub(crate) fn spec(
    transport: Transport,
    wait: Wait,
    rate: f64,
    duration: f64,
    subs: usize,
    payload: usize,
    spin_us: u64,
) -> LoopSpec {
    LoopSpec {
        transport,
        wait,
        rate_hz: rate,
        duration_s: duration,
        extra_subscribers: subs,
        payload_bytes: payload,
        spin_us,
        rt_priority: 0,
    }
}

pub(crate) fn hgrm_series(run_dir: &Path, names: &[(&str, &str)]) -> Vec<crate::plot::Curve> {
    names
        .iter()
        .map(|(file, label)| {
            (
                label.to_string(),
                plot::read_hgrm(&run_dir.join(format!("{file}.hgrm"))),
            )
        })
        .filter(|(_, p)| !p.is_empty())
        .collect()
}

fn bench_loop(a: LoopArgs) -> anyhow::Result<()> {
    let mut s = spec(
        a.transport,
        a.wait,
        a.rate,
        a.duration,
        a.extra_subscribers,
        a.payload,
        a.spin_us,
    );
    s.rt_priority = a.rt_priority;
    s.validate()?;
    let out = a.out.unwrap_or_else(|| {
        PathBuf::from(format!(
            "runs/bench-loop-{}-{}-{}",
            a.transport.name(),
            a.wait.name(),
            std::process::id()
        ))
    });
    let bar = indicatif::ProgressBar::new(1000);
    bar.set_style(
        indicatif::ProgressStyle::with_template("{msg} [{bar:30}] {elapsed}/{duration}")
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    bar.set_message(format!("{} at {} Hz", s.label(), a.rate));
    let run = run_loop(s.clone(), &launcher()?, &mut |f| {
        bar.set_position((f * 1000.0) as u64)
    })?;
    bar.finish_and_clear();
    run.write(&out)?;
    plot::latency(
        &out.join("latency.png"),
        &format!(
            "{} at {} Hz, {} B, {} passive subscribers",
            s.label(),
            a.rate,
            run.result
                .message_bytes
                .get(&Topic::Measurement)
                .copied()
                .unwrap_or(0),
            a.extra_subscribers
        ),
        &hgrm_series(
            &out,
            &[
                ("e2e", "end-to-end"),
                ("hop_measurement", "hop measurement"),
                ("hop_estimate", "hop estimate"),
                ("hop_command", "hop command"),
                ("wake", "plant tick lateness"),
                ("raw_timer", "raw timer lateness"),
            ],
        ),
    )?;
    if a.json {
        println!("{}", serde_json::to_string_pretty(&run.result)?);
    } else {
        print_loop(&run.result, &out);
    }
    Ok(())
}

fn print_loop(r: &LoopResult, out: &Path) {
    println!(
        "{}/{} at {} Hz, {} cycles ({:.0} cycles/s), message {} B, {} passive subscribers",
        r.transport.name(),
        r.wait.name(),
        r.rate,
        r.cycles,
        r.cycles_per_s,
        r.message_bytes
            .get(&Topic::Measurement)
            .copied()
            .unwrap_or(0),
        r.extra_subscribers
    );
    println!(
        "{:<22} {:>9} {:>9} {:>9} {:>9} {:>9} {:>9} {:>10}",
        "us", "p50", "p90", "p99", "p99.9", "p99.99", "max", "count"
    );
    let row = |n: &str, s: &trms_contract::summary::LatencySummary| {
        println!(
            "{:<22} {:>9.1} {:>9.1} {:>9.1} {:>9.1} {:>9.1} {:>9.1} {:>10}",
            n, s.p50, s.p90, s.p99, s.p999, s.p9999, s.max, s.count
        )
    };
    row("end-to-end", &r.e2e_us);
    for (k, v) in &r.hop_us {
        row(&format!("hop {}", k.name()), v);
    }
    for (k, v) in &r.send_us {
        row(&format!("send {}", k.name()), v);
    }
    row("plant tick lateness", &r.wake_us);
    if let Some(t) = &r.raw_timer_us {
        row("raw timer lateness", t);
    }
    println!(
        "deadline misses: loop {} (late commands {}), raw timer {}; CPU {:.0} % of one core; corrupt {}",
        r.deadline_misses,
        r.late_commands,
        r.raw_timer_deadline_misses
            .map_or("n/a".to_string(), |m| m.to_string()),
        100.0 * r.cpu_share,
        r.corrupt_messages
    );
    if r.extra_subscribers > 0 {
        println!(
            "fan-out: {} of {} samples delivered to passive subscribers (send drops {}, gaps {})",
            r.fanout.received, r.fanout.expected, r.fanout.send_dropped, r.fanout.lost
        );
    }
    println!("files: {}", out.display());
}
