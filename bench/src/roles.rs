//! The two processes a benchmark run adds to the stack's own services: passive subscribers
//! (the fan-out load) and the raw timer (the baseline of the same minutes). Both are
//! `trms bench` subcommands the driver starts.

use serde::{Deserialize, Serialize};
use std::path::Path;
use std::time::Duration;
use trms_contract::samples::{CommandV2, EstimateV2, MeasurementV2, Sample};
use trms_contract::stack::StackConfig;
use trms_contract::summary::{self, LatencySummary, SummaryError};
use trms_runtime::clock::{now_ns, sleep_until};
use trms_runtime::latency::Latency;
use trms_runtime::transport::{Endpoint, Msg, Ports, Subscribe, TransportError, Wake, LOOP_BUFFER};

/// What one passive subscriber got, per loop topic (measurement, estimate, command).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct PassiveSummary {
    pub received: [u64; 3],
    /// Seq gaps seen.
    pub lost: [u64; 3],
    pub corrupt: u64,
}

impl PassiveSummary {
    pub fn file_name(i: usize) -> String {
        format!("extra{i}.json")
    }
}

/// How long a passive subscriber lives without input before it gives up.
const IDLE_EXIT: Duration = Duration::from_secs(5);

/// One topic of a passive subscriber.
struct Tap<T: Sample> {
    rx: Box<dyn Subscribe<T>>,
    last: Option<u64>,
    ended: bool,
}

impl<T: Sample> Tap<T> {
    fn open(ports: &Ports) -> Result<Self, TransportError> {
        Ok(Self {
            rx: ports.subscriber::<T>(Wake::Polled, LOOP_BUFFER)?,
            last: None,
            ended: false,
        })
    }
    /// Drains the topic into slot `j` of `s`; whether anything came.
    fn drain(&mut self, s: &mut PassiveSummary, j: usize) -> Result<bool, TransportError> {
        let mut any = false;
        while let Some(m) = self.rx.try_receive()? {
            any = true;
            match m {
                Msg::Corrupt => s.corrupt += 1,
                Msg::Whole(x) if x.stamp().is_end_of_run() => self.ended = true,
                Msg::Whole(x) => {
                    let seq = x.stamp().seq;
                    s.received[j] += 1;
                    if let Some(l) = self.last {
                        s.lost[j] += seq.saturating_sub(l + 1);
                    }
                    self.last = Some(seq);
                }
            }
        }
        Ok(any)
    }
}

/// Passive subscriber `i` of all three loop topics: drains them once a millisecond, never
/// woken by the publishers, counts what it got and what it lost, until the end of the run.
pub fn passive(cfg: &StackConfig, i: usize, max_s: f64) -> Result<(), PassiveError> {
    let ports = Ports::open(cfg, Endpoint::Extra(i))?;
    let mut m = Tap::<MeasurementV2>::open(&ports)?;
    let mut e = Tap::<EstimateV2>::open(&ports)?;
    let mut c = Tap::<CommandV2>::open(&ports)?;
    ports.mark_ready()?;
    let mut s = PassiveSummary::default();
    let hard_end = now_ns() + (max_s * 1e9) as u64;
    let (mut idle_since, mut next) = (now_ns(), now_ns());
    while !(m.ended && e.ended && c.ended) && now_ns() < hard_end {
        next += 1_000_000;
        sleep_until(next);
        let any = m.drain(&mut s, 0)? | e.drain(&mut s, 1)? | c.drain(&mut s, 2)?;
        if any {
            idle_since = now_ns();
        } else if now_ns() - idle_since > IDLE_EXIT.as_nanos() as u64 {
            break;
        }
    }
    summary::write_json(
        Path::new(&cfg.stack.log_dir),
        &PassiveSummary::file_name(i),
        &s,
    )?;
    Ok(())
}

#[derive(Debug, thiserror::Error)]
pub enum PassiveError {
    #[error(transparent)]
    Transport(#[from] TransportError),
    #[error(transparent)]
    Summary(#[from] SummaryError),
}

/// What the raw timer measured.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct TimerSummary {
    pub cycles: u64,
    pub wake_us: LatencySummary,
}

pub const TIMER_SUMMARY: &str = "timer.json";
pub const TIMER_HGRM: &str = "raw_timer.hgrm";

/// The raw timer: an empty loop of absolute-time sleeps at `period_ns` for `duration_s`, with
/// the same timer slack (and priority) as the services; its wake-up lateness, recorded as
/// the services record theirs, into `dir`.
pub fn timer(
    period_ns: u64,
    duration_s: f64,
    rt_priority: u8,
    dir: &Path,
) -> Result<(), SummaryError> {
    let _rt = trms_runtime::rt::setup(rt_priority, -1);
    let mut wake = Latency::new(period_ns);
    let ticks = (duration_s * 1e9 / period_ns as f64).round() as u64;
    let t0 = now_ns() + 10_000_000;
    for k in 0..ticks {
        let sched = t0 + k * period_ns;
        sleep_until(sched);
        wake.record(now_ns().saturating_sub(sched));
    }
    let s = TimerSummary {
        cycles: ticks,
        wake_us: wake.summary(),
    };
    let p = dir.join(TIMER_HGRM);
    wake.write_hgrm(&p)
        .map_err(|cause| SummaryError::Io { path: p, cause })?;
    summary::write_json(dir, TIMER_SUMMARY, &s)?;
    Ok(())
}
