//! `trms inject`: break a running stack on purpose (for people testing their rig, and for the
//! fault-injection tests). The stack is found through its run directory (`pids.json`,
//! `stack.toml`).
//!
//!     trms inject kill controller --run DIR          SIGKILL
//!     trms inject stop controller --for 200 --run DIR   SIGSTOP, wait, SIGCONT
//!     trms inject rogue-command nan --count 50 --run DIR   publish bad commands
//!     trms inject hog --cpus 2 --for 2000            busy threads on every core

use anyhow::Context;
use clap::{Args, Subcommand, ValueEnum};
use nix::sys::signal::{kill, Signal};
use nix::unistd::Pid;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};
use trms_contract::run::{Pids, PIDS_FILE, STACK_FILE};
use trms_contract::samples::{CommandV2, MeasurementV2, Stamp};
use trms_contract::stack::StackConfig;
use trms_contract::summary::read_json;
use trms_contract::topic::ServiceId;
use trms_runtime::clock::now_ns;
use trms_runtime::transport::{Endpoint, Msg, Ports, Wake};

#[derive(Args)]
pub struct InjectArgs {
    #[command(subcommand)]
    fault: Fault,
}

#[derive(Subcommand)]
enum Fault {
    /// SIGKILL a service.
    Kill {
        #[arg(value_enum)]
        service: ServiceId,
        #[arg(long)]
        run: PathBuf,
    },
    /// SIGSTOP a service, then SIGCONT after --for milliseconds.
    Stop {
        #[arg(value_enum)]
        service: ServiceId,
        #[arg(long = "for")]
        for_ms: u64,
        #[arg(long)]
        run: PathBuf,
    },
    /// Publish bad commands on the command topic, timed to the plant's ticks.
    RogueCommand {
        #[arg(value_enum)]
        kind: Rogue,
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

/// What a rogue publisher sends.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum Rogue {
    /// A NaN duty for the current tick.
    Nan,
    /// A duty outside [-1, 1] for the current tick.
    OutOfRange,
    /// A valid duty for a tick five ticks ago.
    Stale,
}

impl Rogue {
    fn command(self, k: u64) -> CommandV2 {
        let (seq, duty) = match self {
            Rogue::Nan => (k, [f64::NAN, 0.5]),
            Rogue::OutOfRange => (k, [0.1, 7.0]),
            Rogue::Stale => (k.saturating_sub(5), [0.3, 0.9]),
        };
        CommandV2 {
            stamp: Stamp {
                seq,
                ..Default::default()
            },
            duty,
            ..Default::default()
        }
    }
}

/// The process of `service` in the stack running in `run`.
pub fn pid_of(run: &Path, service: ServiceId) -> anyhow::Result<Pid> {
    let p = run.join(PIDS_FILE);
    let pids: Pids = read_json(&p)
        .with_context(|| format!("cannot read {} (is a stack running there?)", p.display()))?;
    let pid = pids
        .get(&service)
        .with_context(|| format!("no {service} in {}", p.display()))?;
    Ok(Pid::from_raw(*pid as i32))
}

pub fn run(a: InjectArgs) -> anyhow::Result<()> {
    match a.fault {
        Fault::Kill { service, run } => {
            kill(pid_of(&run, service)?, Signal::SIGKILL)
                .with_context(|| format!("cannot kill {service}"))?;
        }
        Fault::Stop {
            service,
            for_ms,
            run,
        } => {
            let pid = pid_of(&run, service)?;
            kill(pid, Signal::SIGSTOP).with_context(|| format!("cannot stop {service}"))?;
            std::thread::sleep(Duration::from_millis(for_ms));
            kill(pid, Signal::SIGCONT).with_context(|| format!("cannot continue {service}"))?;
        }
        Fault::RogueCommand { kind, count, run } => rogue(kind, count, &run)?,
        Fault::Hog { cpus, for_ms } => hog(cpus, Duration::from_millis(for_ms)),
    }
    Ok(())
}

fn hog(cpus: usize, d: Duration) {
    let end = Instant::now() + d;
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

/// A separate publisher on the command topic, sending `count` bad commands timed to the
/// plant's ticks (it follows the measurements).
fn rogue(kind: Rogue, count: u64, run: &Path) -> anyhow::Result<()> {
    let cfg = StackConfig::load(&run.join(STACK_FILE))?;
    let ports = Ports::open(&cfg, Endpoint::Tool("rogue"))?;
    let mut meas = ports.subscriber::<MeasurementV2>(Wake::Woken, 16)?;
    let mut cmds = ports.publisher::<CommandV2>()?;
    let mut sent = 0;
    let give_up = now_ns() + 30_000_000_000;
    while sent < count && now_ns() < give_up {
        if let Some(Msg::Whole(m)) = meas.receive_blocking(Duration::from_millis(100))? {
            // The run has ended: a command "for" the marker would be a marker itself (or,
            // stale, a seq near 2^64 the logger would wait for).
            if m.stamp.is_end_of_run() {
                break;
            }
            let mut c = kind.command(m.stamp.seq);
            c.stamp.published_ns = now_ns();
            cmds.publish(&c);
            sent += 1;
        }
    }
    println!(
        "sent {sent} {} commands",
        kind.to_possible_value()
            .map_or("rogue".into(), |v| v.get_name().to_string())
    );
    Ok(())
}
