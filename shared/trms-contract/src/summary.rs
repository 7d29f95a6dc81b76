//! What each service reports when it ends: one `Serialize + Deserialize` type per service,
//! written by the service into the run directory and read back by `trms run`, `trms bench`
//! and the tests. A renamed field fails to parse instead of silently reading as zero.

use crate::stack::{Mode, Transport, Wait};
use crate::topic::ServiceId;
use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use thiserror::Error;
use trms_core::gate::{GateCounters, SafeCause};
use trms_core::indices::Indices;

/// Percentiles of one latency histogram, in microseconds.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, Default)]
pub struct LatencySummary {
    pub count: u64,
    pub p50: f64,
    pub p90: f64,
    pub p99: f64,
    pub p999: f64,
    pub p9999: f64,
    pub max: f64,
    /// Values outside the histogram's range (counted, not recorded).
    pub out_of_range: u64,
    pub deadline_us: f64,
    pub deadline_misses: u64,
}

/// What the real-time setup of a loop thread was granted.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct RtReport {
    pub fifo_priority: Option<u8>,
    pub warnings: Vec<String>,
}

/// A sender's deliveries.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct SendStats {
    /// Messages handed to a receiver.
    pub sent: u64,
    /// Deliveries that failed (a loan or send refused, a receiver's queue full or gone); a
    /// failed delivery never blocks the sender.
    pub failed: u64,
}

/// How a loop thread waited: the strategy and how often a polling wait fell back to
/// blocking (the input came later than learned).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct WaitReport {
    pub strategy: Wait,
    /// Whether this wait was allowed to busy-poll (timed: only as many as there are cores).
    pub spins: bool,
    pub fallbacks: u64,
}

/// One stay in the safe state.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Episode {
    /// Tick of the last valid command before the outage, and of the safe-state entry.
    pub last_valid_tick: u64,
    pub entry_tick: u64,
    pub detection_ticks: u32,
    /// First tick with a fresh valid command again (None: the run ended in the safe state).
    pub exit_tick: Option<u64>,
    pub cause: SafeCause,
}

/// One restart of the plant: the ticks from `from_tick` (the checkpoint's next tick) to
/// `at_tick` (the first tick of the new process) were not run by the loop (the few after
/// the checkpoint may have been, by the dead process, before it died).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Resumed {
    pub from_tick: u64,
    pub at_tick: u64,
}

/// Implemented by every service's summary: where it lives in the run directory.
pub trait ServiceSummary: Serialize + DeserializeOwned {
    const SERVICE: ServiceId;
    /// `plant.json`, ...; segment n > 0 (a restarted logger) is `logger.n.json`.
    fn file_name(segment: u32) -> String {
        crate::run::segment_file(&format!("{}.json", Self::SERVICE.name()), segment)
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PlantSummary {
    pub mode: Mode,
    pub transport: Transport,
    pub ticks: u64,
    /// Duration of the tick loop, s (throughput = ticks / loop_s).
    pub loop_s: f64,
    /// The safety gate's counters over the whole run (restarts included).
    pub gate: GateCounters,
    /// Seq of the first command that did not arrive in time (None: every command did).
    pub first_missing_seq: Option<u64>,
    pub episodes: Vec<Episode>,
    pub wake_late_us: LatencySummary,
    pub e2e_us: LatencySummary,
    /// Command publish to its arrival at the plant.
    pub hop_us: LatencySummary,
    /// Time inside the measurement's publish call.
    pub send_us: LatencySummary,
    pub send: SendStats,
    pub tick_wait: WaitReport,
    pub command_wait: WaitReport,
    /// Commands whose bytes were damaged (sockets: a cut datagram), never applied.
    pub corrupt_inputs: u64,
    pub rt: RtReport,
    /// Restarts of the plant during this run, oldest first (the counters above include the
    /// ticks of the earlier processes up to their last checkpoint).
    pub resumes: Vec<Resumed>,
    /// Ticks whose sensor read or actuator write failed (each puts the plant in its safe state).
    pub io_read_failures: u64,
    pub io_write_failures: u64,
}

impl ServiceSummary for PlantSummary {
    const SERVICE: ServiceId = ServiceId::Plant;
}

/// What the one stage loop counts, for the observer and the controller alike.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
pub struct StageReport {
    /// Inputs handled.
    pub processed: u64,
    /// Times the step functions restarted after a gap upstream.
    pub gap_restarts: u64,
    pub corrupt_inputs: u64,
    /// Input publish to its arrival here.
    pub hop_us: LatencySummary,
    /// Time inside this stage's publish call.
    pub send_us: LatencySummary,
    pub send: SendStats,
    pub wait: WaitReport,
    pub rt: RtReport,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ObserverSummary {
    pub stage: StageReport,
    /// Measurements that came without the previous tick's command (no delta1 for the SMDO).
    pub without_previous_command: u64,
    pub observer_compute_us: LatencySummary,
    pub levant_compute_us: LatencySummary,
}

impl ServiceSummary for ObserverSummary {
    const SERVICE: ServiceId = ServiceId::Observer;
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ControllerSummary {
    pub stage: StageReport,
    pub controller_compute_us: LatencySummary,
}

impl ServiceSummary for ControllerSummary {
    const SERVICE: ServiceId = ServiceId::Controller;
}

/// Gap accounting for one topic: every seq is either received or counted missing.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Seqs {
    pub received: u64,
    pub missed: u64,
    /// First seq of this segment.
    pub first: Option<u64>,
    /// The next seq expected.
    #[serde(skip)]
    next: u64,
}

impl Seqs {
    pub fn see(&mut self, seq: u64) {
        if self.received == 0 {
            // A segment starts where its first sample is (the previous segment, or nobody,
            // accounts for what came before).
            self.next = seq;
            self.first = Some(seq);
        }
        if seq >= self.next {
            self.missed += seq - self.next;
            self.next = seq + 1;
        }
        self.received += 1;
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LoggerSummary {
    /// Segment number (0 first; a restarted logger writes the next one).
    pub segment: u32,
    pub rows: u64,
    pub measurement: Seqs,
    pub estimate: Seqs,
    pub command: Seqs,
    /// Ticks whose command arrived but whose measurement or estimate was lost.
    pub incomplete_ticks: u64,
    /// Health reports received from all services (health.csv).
    pub health_reports: u64,
    /// Raw samples not written to samples.bin because writing failed (full disk, ...).
    pub binlog_unwritten: u64,
    /// Trajectory rows assembled but not written (the file could not be created or written).
    pub rows_unwritten: u64,
    pub indices: Indices,
}

impl ServiceSummary for LoggerSummary {
    const SERVICE: ServiceId = ServiceId::Logger;
}

/// What the zenoh bridge did (`bridge.json`).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct BridgeSummary {
    /// Samples drained from the stack, per loop topic, and health reports.
    pub measurement: Seqs,
    pub estimate: Seqs,
    pub command: Seqs,
    pub health_reports: u64,
    /// Messages handed to zenoh, and those it refused (no session yet, a closed session).
    pub published: u64,
    pub failed: u64,
    /// zenoh sessions opened (more than one: it reconnected after losing its session).
    pub sessions: u64,
    pub episodes: u64,
}

impl ServiceSummary for BridgeSummary {
    const SERVICE: ServiceId = ServiceId::Bridge;
}

#[derive(Debug, Error)]
pub enum SummaryError {
    #[error("{}: {cause}", path.display())]
    Io {
        path: PathBuf,
        cause: std::io::Error,
    },
    #[error("{}: not a valid summary ({cause})", path.display())]
    Format {
        path: PathBuf,
        cause: serde_json::Error,
    },
}

/// Writes `value` as pretty JSON to `dir/name` (through a temporary file and a rename, so a
/// reader never sees half a summary), creating `dir`.
pub fn write_json(dir: &Path, name: &str, value: &impl Serialize) -> Result<PathBuf, SummaryError> {
    let io = |path: &Path| {
        let path = path.to_path_buf();
        move |cause| SummaryError::Io { path, cause }
    };
    std::fs::create_dir_all(dir).map_err(io(dir))?;
    let p = dir.join(name);
    let text = serde_json::to_string_pretty(value).map_err(|cause| SummaryError::Format {
        path: p.clone(),
        cause,
    })?;
    let tmp = dir.join(format!(".{name}.tmp"));
    std::fs::write(&tmp, text + "\n").map_err(io(&tmp))?;
    std::fs::rename(&tmp, &p).map_err(io(&p))?;
    Ok(p)
}

/// Reads JSON of type `T` from `path`.
pub fn read_json<T: DeserializeOwned>(path: &Path) -> Result<T, SummaryError> {
    let text = std::fs::read_to_string(path).map_err(|cause| SummaryError::Io {
        path: path.to_path_buf(),
        cause,
    })?;
    serde_json::from_str(&text).map_err(|cause| SummaryError::Format {
        path: path.to_path_buf(),
        cause,
    })
}

/// Writes a service's summary of segment `segment` into `dir`.
pub fn write<S: ServiceSummary>(dir: &Path, segment: u32, s: &S) -> Result<PathBuf, SummaryError> {
    write_json(dir, &S::file_name(segment), s)
}

/// Reads a service's summary of segment `segment` from `dir`.
pub fn read<S: ServiceSummary>(dir: &Path, segment: u32) -> Result<S, SummaryError> {
    read_json(&dir.join(S::file_name(segment)))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn seqs_count_every_gap_once() {
        let mut s = Seqs::default();
        for k in [10, 11, 14, 15, 13, 20] {
            s.see(k);
        }
        assert_eq!(s.first, Some(10));
        assert_eq!(s.received, 6);
        assert_eq!(
            s.missed,
            2 + 4,
            "12-13 and 16-19 (13 came late, still counted)"
        );
    }

    #[test]
    fn a_summary_round_trips_and_a_renamed_field_is_refused() {
        let dir = std::env::temp_dir().join(format!("trms-summary-{}", std::process::id()));
        let s = ControllerSummary {
            stage: StageReport {
                processed: 42,
                ..Default::default()
            },
            controller_compute_us: LatencySummary {
                p50: 0.5,
                ..Default::default()
            },
        };
        let p = write(&dir, 0, &s).unwrap();
        assert!(p.ends_with("controller.json"));
        assert_eq!(read::<ControllerSummary>(&dir, 0).unwrap(), s);
        let text = std::fs::read_to_string(&p).unwrap();
        std::fs::write(&p, text.replace("controller_compute_us", "compute_us")).unwrap();
        let e = read::<ControllerSummary>(&dir, 0).unwrap_err().to_string();
        assert!(e.contains("controller_compute_us"), "{e}");
        assert!(read::<PlantSummary>(&dir, 0).is_err(), "no plant.json");
        let _ = std::fs::remove_dir_all(&dir);
    }
}
