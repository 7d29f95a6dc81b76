//! What `trms run` reports for a whole run (`summary.json`, `--json`): the services'
//! summaries joined with the logger's trajectory, the fault report and the supervisor's
//! restarts. Typed, so the tests, the soak and the monitor read the same fields the run wrote.

use crate::stack::Mode;
use crate::summary::{LatencySummary, Resumed, Seqs};
use crate::topic::ServiceId;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::PathBuf;
use trms_core::gate::SafeCause;
use trms_core::Axes;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunSummary {
    pub scenario: String,
    pub controller: String,
    pub mode: Mode,
    pub cycles: u64,
    pub cycles_per_s: f64,
    /// Commands that reached the plant later than the e2e budget.
    pub deadline_misses: u64,
    /// NaN where it cannot be known (a rig has no true angle): `null` in JSON.
    #[serde(deserialize_with = "nan_as_null")]
    pub error_index: Axes<f64>,
    #[serde(deserialize_with = "nan_as_null")]
    pub control_index: Axes<f64>,
    #[serde(deserialize_with = "nan_as_null")]
    pub chattering: Axes<f64>,
    pub latency_us: RunLatency,
    pub plant: PlantBrief,
    pub logger: LoggerBrief,
    pub faults: FaultSummary,
    /// The plant's real-time priority as granted (None: SCHED_OTHER).
    pub fifo_priority: Option<u8>,
    pub wall_s: f64,
    pub run_dir: PathBuf,
}

/// serde_json writes a non-finite number as `null`; reading the summary back must give NaN
/// again, not refuse the file.
fn nan_as_null<'de, D: serde::Deserializer<'de>>(d: D) -> Result<Axes<f64>, D::Error> {
    let a = Axes::<Option<f64>>::deserialize(d)?;
    Ok(Axes {
        h: a.h.unwrap_or(f64::NAN),
        v: a.v.unwrap_or(f64::NAN),
    })
}

/// Every stage's latency, measured from the tick's schedule where it is a deadline.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunLatency {
    pub e2e: LatencySummary,
    pub wake: LatencySummary,
    pub observer_compute: LatencySummary,
    pub levant_compute: LatencySummary,
    pub controller_compute: LatencySummary,
    pub hop_plant_observer: LatencySummary,
    pub hop_observer_controller: LatencySummary,
    pub hop_controller_plant: LatencySummary,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PlantBrief {
    pub missing_commands: u64,
    pub first_missing_seq: Option<u64>,
    pub stale_commands: u64,
    pub invalid_commands: u64,
    pub safe_state_entries: u64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LoggerBrief {
    /// Ticks written in some segment of the trajectory.
    pub received: u64,
    /// Ticks the plant ran that no segment holds.
    pub missed: u64,
    pub segments: u32,
    /// The last segment's accounting (None: the last logger was killed before it wrote it).
    pub measurement: Option<Seqs>,
    pub estimate: Option<Seqs>,
    pub command: Option<Seqs>,
    pub rows_unwritten: Option<u64>,
    pub binlog_unwritten: Option<u64>,
}

/// A restart made by the supervisor.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RestartEvent {
    pub service: ServiceId,
    /// How the process ended (`signal: 9 (SIGKILL)`, `exit status: 4`).
    pub exit: String,
    /// Seconds since the start of the run.
    pub at_s: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FaultSummary {
    pub safe_state_entries: u64,
    pub max_detection_ticks: u64,
    pub invalid_commands_rejected: u64,
    pub stale_commands_rejected: u64,
    pub invalid_commands_applied: u64,
    pub io_read_failures: u64,
    pub io_write_failures: u64,
    /// Restarts per service (every service listed, 0 when it never restarted).
    pub restarts: BTreeMap<ServiceId, u32>,
    pub plant_resumes: Vec<Resumed>,
    pub events: Vec<RestartEvent>,
    pub episodes: usize,
    pub detection_ticks: Spread,
    pub recovery_s: RecoveryStats,
    pub per_episode: Vec<EpisodeReport>,
}

/// Median and maximum of a set (None when it is empty).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Spread {
    pub p50: Option<f64>,
    pub max: Option<f64>,
}

#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct RecoveryStats {
    /// First return into the pre-fault band after the exit from the safe state, s.
    pub p50: Option<f64>,
    pub max: Option<f64>,
    pub unrecovered: usize,
    /// Back in the band and staying there for a second, s.
    pub settled_p50: Option<f64>,
    pub settled_max: Option<f64>,
    pub unsettled: usize,
    pub settling_cut_by_next_episode: usize,
}

/// One safe-state episode as the fault report judges it.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct EpisodeReport {
    pub cause: SafeCause,
    pub entry_tick: u64,
    pub last_valid_tick: u64,
    pub detection_ticks: u32,
    pub exit_tick: Option<u64>,
    /// The pre-fault band: the largest error over the window before the fault, plus margin.
    pub band_rad: f64,
    pub band_from_tick: u64,
    /// The largest error from the fault to one second after the exit.
    pub worst_error_rad: f64,
    pub recovery_s: Option<f64>,
    pub settled_s: Option<f64>,
    pub settling_cut_by_next_episode: bool,
}

/// `pids.json` in a run directory: the process of each running service (how `trms inject`
/// and the monitor find a stack).
pub type Pids = BTreeMap<ServiceId, u32>;
pub const PIDS_FILE: &str = "pids.json";
/// `restarts.json` in a run directory: the supervisor's restarts per service so far
/// (rewritten after each restart; how the monitor knows restarts from before it attached).
pub type Restarts = BTreeMap<ServiceId, u32>;
pub const RESTARTS_FILE: &str = "restarts.json";
/// `lost-ticks.csv` (one per logger segment): inclusive ranges `first_tick,last_tick` of the
/// ticks the logger could not assemble (a sample lost upstream or overwritten while it
/// lagged); a range may be split in two where a flush fell.
pub const LOST_TICKS_FILE: &str = "lost-ticks.csv";
/// The logger's per-second latency histograms (HdrHistogram's interval-log format, tagged
/// `e2e` and `chain`), what a benchmark compares seconds of one run by.
pub const INTERVALS_FILE: &str = "latency-intervals.hlog";
/// The run's own copy of its configuration, in the run directory.
pub const STACK_FILE: &str = "stack.toml";

/// The name of a logger segment's file: `name` for segment 0, `stem.N.ext` after that (a
/// restarted logger writes the next segment: trajectory.1.csv, samples.1.bin, ...).
pub fn segment_file(name: &str, segment: u32) -> String {
    match (segment, name.rsplit_once('.')) {
        (0, _) | (_, None) => name.to_string(),
        (n, Some((stem, ext))) => format!("{stem}.{n}.{ext}"),
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn an_index_that_cannot_be_known_reads_back_as_nan() {
        #[derive(serde::Serialize, serde::Deserialize)]
        struct S {
            #[serde(deserialize_with = "super::nan_as_null")]
            i: trms_core::Axes<f64>,
        }
        let text = serde_json::to_string(&S {
            i: trms_core::Axes {
                h: f64::NAN,
                v: 0.5,
            },
        })
        .unwrap();
        assert_eq!(text, r#"{"i":{"h":null,"v":0.5}}"#);
        let back: S = serde_json::from_str(&text).unwrap();
        assert!(back.i.h.is_nan() && back.i.v == 0.5);
    }

    #[test]
    fn segments_are_numbered_before_the_extension() {
        assert_eq!(super::segment_file("trajectory.csv", 0), "trajectory.csv");
        assert_eq!(super::segment_file("trajectory.csv", 3), "trajectory.3.csv");
        assert_eq!(super::segment_file("logger.json", 1), "logger.1.json");
    }
}
