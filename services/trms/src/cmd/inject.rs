//! `trms inject`: break a running stack on purpose (for people testing their rig, and for the
//! fault-injection tests). The stack is found through its run directory (`pids.json`,
//! `stack.toml`).
//!
//!     trms inject kill controller --run DIR          SIGKILL
//!     trms inject stop controller --for 200 --run DIR   SIGSTOP, wait, SIGCONT
//!     trms inject rogue-command nan --count 50 --run DIR   publish bad commands
//!     trms inject hog --cpus 2 --for 2000            busy threads on every core

use anyhow::{bail, Context};
use clap::{Args, Subcommand};
use nix::sys::signal::{kill, Signal};
use nix::unistd::Pid;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};
use trms_ipc::ports::{node, open, send, Topic};
use trms_ipc::samples::{CommandV1, MeasurementV1, Stamp};
use trms_ipc::stack::StackConfig;
use trms_ipc::timing::now_ns;

#[derive(Args)]
pub struct InjectArgs {
    #[command(subcommand)]
    fault: Fault,
}

#[derive(Subcommand)]
enum Fault {
    /// SIGKILL a service.
    Kill {
        service: String,
        #[arg(long)]
        run: PathBuf,
    },
    /// SIGSTOP a service, then SIGCONT after --for milliseconds.
    Stop {
        service: String,
        #[arg(long = "for")]
        for_ms: u64,
        #[arg(long)]
        run: PathBuf,
    },
    /// Publish bad commands on the command service: nan, out-of-range or stale.
    RogueCommand {
        kind: String,
        #[arg(long, default_value_t = 100)]
        count: u64,
        #[arg(long)]
        run: PathBuf,
    },
    /// Busy-loop threads on N CPUs for --for milliseconds.
    Hog {
        #[arg(long, default_value_t = 2)]
        cpus: usize,
        #[arg(long = "for")]
        for_ms: u64,
    },
}

fn pid_of(run: &Path, service: &str) -> anyhow::Result<Pid> {
    let p = run.join("pids.json");
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&p).with_context(|| {
            format!("cannot read {} (is a stack running there?)", p.display())
        })?)?;
    let pid = v[service].as_u64().with_context(|| {
        format!(
            "no service `{service}` in {} (plant, observer, controller, logger)",
            p.display()
        )
    })?;
    Ok(Pid::from_raw(pid as i32))
}

pub fn run(a: InjectArgs) -> anyhow::Result<()> {
    match a.fault {
        Fault::Kill { service, run } => {
            kill(pid_of(&run, &service)?, Signal::SIGKILL)
                .with_context(|| format!("cannot kill {service}"))?;
        }
        Fault::Stop {
            service,
            for_ms,
            run,
        } => {
            let pid = pid_of(&run, &service)?;
            kill(pid, Signal::SIGSTOP).with_context(|| format!("cannot stop {service}"))?;
            std::thread::sleep(Duration::from_millis(for_ms));
            kill(pid, Signal::SIGCONT).with_context(|| format!("cannot continue {service}"))?;
        }
        Fault::RogueCommand { kind, count, run } => rogue(&kind, count, &run)?,
        Fault::Hog { cpus, for_ms } => {
            let end = Instant::now() + Duration::from_millis(for_ms);
            let threads: Vec<_> = (0..cpus.max(1))
                .map(|_| {
                    std::thread::spawn(move || {
                        let mut x = 0u64;
                        while Instant::now() < end {
                            x = x.wrapping_mul(6364136223846793005).wrapping_add(1);
                            std::hint::black_box(x);
                        }
                    })
                })
                .collect();
            for t in threads {
                let _ = t.join();
            }
        }
    }
    Ok(())
}

/// A separate publisher on the command service, sending `count` bad commands timed to the
/// plant's ticks (it follows the measurements): NaN duty, duty out of [-1, 1], or a stale seq.
fn rogue(kind: &str, count: u64, run: &Path) -> anyhow::Result<()> {
    let make: fn(u64) -> CommandV1 = match kind {
        "nan" => |k| CommandV1 {
            stamp: Stamp {
                seq: k,
                ..Default::default()
            },
            duty: [f64::NAN, 0.5],
            ..Default::default()
        },
        "out-of-range" => |k| CommandV1 {
            stamp: Stamp {
                seq: k,
                ..Default::default()
            },
            duty: [0.1, 7.0],
            ..Default::default()
        },
        "stale" => |k| CommandV1 {
            stamp: Stamp {
                seq: k.saturating_sub(5),
                ..Default::default()
            },
            duty: [0.3, 0.9],
            ..Default::default()
        },
        _ => bail!("unknown rogue command `{kind}` (expected nan, out-of-range or stale)"),
    };
    let p = run.join("stack.toml");
    let cfg = StackConfig::from_toml_str(
        &std::fs::read_to_string(&p).with_context(|| format!("cannot read {}", p.display()))?,
    )?;
    let n = node(&cfg.iceoryx()?, "rogue")?;
    let (msub, mlis) =
        open::<MeasurementV1>(&n, &cfg.stack.instance, Topic::Measurement)?.subscriber(16)?;
    let (cpub, cnot) = open::<CommandV1>(&n, &cfg.stack.instance, Topic::Command)?.publisher()?;
    let mut sent = 0;
    let give_up = now_ns() + 30_000_000_000;
    while sent < count && now_ns() < give_up {
        let _ = mlis.timed_wait(|_| {}, Duration::from_millis(100));
        while let Ok(Some(s)) = msub.receive() {
            let mut c = make(s.payload().stamp.seq);
            c.stamp.published_ns = now_ns();
            send(&cpub, &cnot, c);
            sent += 1;
        }
    }
    println!("sent {sent} {kind} commands");
    Ok(())
}
