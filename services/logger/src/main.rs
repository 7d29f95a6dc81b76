//! trms-logger: subscribes to every topic, writes every tick it can assemble to
//! `trajectory.csv` (the same columns as `trms sim`) and every raw sample to `samples.bin`,
//! and accounts for every sample it missed by sequence number. It never slows the loop: it
//! polls every 10 ms instead of waking on every sample, its subscriber buffers are large and
//! the publishers overwrite the oldest sample when it lags (safe overflow, no back-pressure).
//!
//! Exit codes: 0 end of run or SIGINT/SIGTERM (files flushed), 2 bad configuration, 3
//! transport failure, 4 upstream silent (see `trms_runtime::silence`).

mod assemble;
mod end;
mod outputs;

use assemble::{Assembler, Tick};
use end::{Poll, RunEnd};
use outputs::{next_segment, Interval, Outputs};
use std::path::{Path, PathBuf};
use std::time::Duration;
use trms_contract::samples::{CommandV2, EstimateV2, HealthV1, MeasurementV2, Sample};
use trms_contract::stack::StackConfig;
use trms_contract::summary::LoggerSummary;
use trms_contract::topic::ServiceId;
use trms_core::indices::IndexAccumulator;
use trms_runtime::clock::now_ns;
use trms_runtime::health::{Figures, HealthReporter};
use trms_runtime::heartbeat::Heartbeat;
use trms_runtime::service::{exit, load, parse_args, stop_flag, stopped, write_report, OrExit};
use trms_runtime::silence::Silence;
use trms_runtime::transport::{Endpoint, Msg, Ports, Subscribe, TransportError, Wake};

#[derive(clap::Parser)]
struct Args {
    /// The stack's configuration (TOML: `trms config --stack` prints every key).
    #[arg(long)]
    config: PathBuf,
}

/// Poll instead of waking on every event: a wake-up per tick would take CPU from the loop on
/// a 2-core machine; the subscriber buffers hold a second of samples.
const POLL: Duration = Duration::from_millis(10);
/// Samples of one topic in one poll above which the logger polls again without sleeping
/// (an eighth of its buffer; a 1 kHz loop brings 10 per poll).
const CATCH_UP: usize = BUFFER / 8;
const BUFFER: usize = 1024;

fn main() {
    // The ports drop at the end of `run`, which removes their shared memory.
    std::process::exit(run());
}

/// The logger's subscribers.
struct Inputs {
    health: Box<dyn Subscribe<HealthV1>>,
    command: Box<dyn Subscribe<CommandV2>>,
    estimate: Box<dyn Subscribe<EstimateV2>>,
    measurement: Box<dyn Subscribe<MeasurementV2>>,
}

impl Inputs {
    fn open(ports: &Ports) -> Result<Self, TransportError> {
        // Measurements last: the plant starts once it sees the measurement subscribers, and
        // by then the others must exist, or the first commands are lost to the log.
        Ok(Self {
            health: ports.subscriber(Wake::Polled, 64)?,
            command: ports.subscriber(Wake::Polled, BUFFER)?,
            estimate: ports.subscriber(Wake::Polled, BUFFER)?,
            measurement: ports.subscriber(Wake::Polled, BUFFER)?,
        })
    }
}

/// Drains one subscriber: `f` for every whole sample except the end-of-run marker; returns
/// (anything received, end-of-run seen).
/// Takes every waiting sample; (how many, whether the end of the run was among them).
fn drain<T: Sample>(
    rx: &mut dyn Subscribe<T>,
    mut f: impl FnMut(&T),
) -> Result<(usize, bool), TransportError> {
    let (mut any, mut ended) = (0, false);
    while let Some(m) = rx.try_receive()? {
        any += 1;
        if let Msg::Whole(s) = m {
            if s.stamp().is_end_of_run() {
                ended = true;
            } else {
                f(&s);
            }
        }
    }
    Ok((any, ended))
}

fn run() -> i32 {
    let a: Args = parse_args();
    let cfg = load(&a.config);
    let ports = Ports::open(&cfg, Endpoint::Service(ServiceId::Logger)).or_exit(exit::IPC);
    let mut inputs = Inputs::open(&ports).or_exit(exit::IPC);
    let mut health = HealthReporter::new(&ports, ServiceId::Logger).or_exit(exit::IPC);
    ports.mark_ready().or_exit(exit::IPC);
    let stop = stop_flag();
    let mut hb = Heartbeat::start();
    let dir = Path::new(&cfg.stack.log_dir);
    std::fs::create_dir_all(dir)
        .map_err(|e| format!("cannot create {}: {e}", dir.display()))
        .or_exit(exit::CONFIG);
    // A full disk (or a file-size limit) must end in failed writes the logger counts, never
    // in the signal that would kill it.
    // SAFETY: setting a signal's disposition to ignore has no memory-safety preconditions.
    unsafe {
        nix::libc::signal(nix::libc::SIGXFSZ, nix::libc::SIG_IGN);
    }
    let quota = outputs::quota(cfg.stack.log_quota_mb);
    let mut out = Outputs::open(dir, next_segment(dir), &quota, cfg.core.loop_.rate_hz);
    let mut asm = Assembler::new(cfg.core.loop_.dt());
    let mut acc = indices(&cfg);
    hb.ready("ports up, logging");
    let rate = cfg.core.loop_.rate_hz;
    let code = match log_until_end(
        &mut inputs,
        &mut out,
        &mut asm,
        &mut acc,
        &mut health,
        (&hb, &stop, dir, rate),
        Silence::new(now_ns(), Duration::from_millis(cfg.stack.wait_for_peers_ms)),
    ) {
        Ok(code) => code,
        Err(e) => {
            eprintln!("error: {e}");
            exit::IPC
        }
    };
    hb.stopping();
    out.close();
    let seg = out.segment;
    let s = LoggerSummary {
        segment: seg,
        rows: asm.rows,
        measurement: asm.measurement,
        estimate: asm.estimate,
        command: asm.command,
        incomplete_ticks: asm.incomplete,
        health_reports: out.health_reports,
        binlog_unwritten: out.binlog_unwritten,
        rows_unwritten: out.rows_unwritten,
        indices: acc.finish(),
    };
    write_report(&cfg.stack.log_dir, seg, &s, &[]);
    code
}

fn indices(cfg: &StackConfig) -> IndexAccumulator {
    let c = &cfg.core;
    let dt = c.loop_.dt();
    IndexAccumulator::new(
        dt,
        (c.indices.sample_period_s / dt).round() as u64,
        c.indices.settle_window_s,
        c.actuator.duty_min,
        c.actuator.duty_max,
    )
}

/// Polls every topic until the end of the run, SIGINT/SIGTERM or silence; the exit code.
fn log_until_end(
    inputs: &mut Inputs,
    out: &mut Outputs,
    asm: &mut Assembler,
    acc: &mut IndexAccumulator,
    health: &mut HealthReporter,
    (hb, stop, dir, rate_hz): (&Heartbeat, &std::sync::atomic::AtomicBool, &Path, f64),
    mut silence: Silence,
) -> Result<i32, TransportError> {
    let mut end = RunEnd::default();
    let mut polls = 0u64;
    let mut backlog = 0;
    while !stopped(stop) {
        // A lockstep run (or a logger that fell behind) fills a poll with far more than
        // 10 ms of a 1 kHz loop: poll again at once rather than let the buffers overflow.
        if backlog < CATCH_UP {
            std::thread::sleep(POLL);
        }
        polls += 1;
        if polls.is_multiple_of(100) {
            // Once a second the files catch up, so health.csv and the trajectory are never
            // more than a second behind for someone reading them live; after a failed write,
            // a new segment is tried.
            out.flush();
            if out.should_retry() {
                out.rotate(dir, rate_hz);
            }
        }
        hb.progress();
        let (m_any, m_end) = drain(&mut *inputs.measurement, |m| {
            asm.measurement(m);
            out.sample(m);
            if m.command_e2e_ns > 0 && !m.stamp.is_end_of_run() {
                let k = m.stamp.seq.saturating_sub(1);
                out.interval(Interval::E2e, k, m.command_e2e_ns);
            }
        })?;
        drain(&mut *inputs.health, |h| out.health(h))?;
        let (e_any, _) = drain(&mut *inputs.estimate, |e| {
            asm.estimate(e);
            out.sample(e);
        })?;
        let (c_any, c_end) = drain(&mut *inputs.command, |c| {
            asm.command(c);
            out.sample(c);
        })?;
        backlog = m_any.max(e_any).max(c_any);
        let any = backlog > 0;
        // A poll without samples after samples: the plant's marker may have been lost (UDP).
        let lost_marker = !any && silence.has_heard() && inputs.measurement.ended_out_of_band();
        let complete = end.complete_after(Poll {
            now_ns: now_ns(),
            plant_marker: m_end || lost_marker,
            chain_marker: c_end,
            any,
        });
        asm.assemble(complete, |t| match t {
            Tick::Row(rec, c) => {
                acc.push(rec.k, rec.reference.raw, rec.truth.angle, rec.applied);
                out.row(
                    rec,
                    c.stamp.published_ns.saturating_sub(c.stamp.scheduled_ns),
                );
            }
            Tick::Lost(k) => out.lost(k),
        });
        health.tick(Figures {
            processed: asm.rows,
            last_seq: asm.last_row(),
            deadline_misses: 0,
            missing: asm.incomplete
                + asm.measurement.missed
                + asm.estimate.missed
                + asm.command.missed,
        });
        if complete {
            return Ok(exit::OK);
        }
        if any {
            silence.heard(now_ns());
        } else if silence.too_long(now_ns()) {
            eprintln!("error: {}", silence.reason("sample"));
            return Ok(exit::UPSTREAM_TIMEOUT);
        }
    }
    Ok(exit::OK)
}
