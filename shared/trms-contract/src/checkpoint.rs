//! The plant's checkpoint file (`plant.checkpoint.json` in the log directory): written by the
//! plant's checkpoint thread, read by a restarted plant (to resume) and by `trms soak` (its
//! live progress line). One type for both, so a renamed field cannot silently read as 0.

use crate::summary::{Episode, Resumed};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use std::time::Duration;
use trms_core::gate::GateCounters;
use trms_core::model::RateState;
use trms_core::Axes;

/// A checkpoint older than this is from another run (or a long-dead one): ignored.
pub const MAX_AGE: Duration = Duration::from_secs(30);

/// The run's counters that survive a restart.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Counters {
    pub ticks: u64,
    pub gate: GateCounters,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Checkpoint {
    pub instance: String,
    /// Schedule of tick 0 and the period, ns (monotonic clock).
    pub t0_ns: u64,
    pub period_ns: u64,
    /// The next tick to run and the true state at its start.
    pub next_k: u64,
    pub angle: [f64; 2],
    pub rate: [f64; 2],
    pub rotor: [f64; 2],
    pub counters: Counters,
    /// When this was captured, monotonic ns.
    pub captured_ns: u64,
    /// Every restart of this run so far.
    pub resumes: Vec<Resumed>,
    /// Every safe-state episode of this run so far (all processes).
    #[serde(default)]
    pub episodes: Vec<Episode>,
}

impl Checkpoint {
    pub fn state(&self) -> RateState {
        RateState {
            angle: Axes::new(self.angle[0], self.angle[1]),
            rate: Axes::new(self.rate[0], self.rate[1]),
            rotor: Axes::new(self.rotor[0], self.rotor[1]),
        }
    }
}

pub fn path(log_dir: impl AsRef<Path>) -> PathBuf {
    log_dir.as_ref().join("plant.checkpoint.json")
}

/// The checkpoint to resume from, if there is a fresh one of this instance and period.
pub fn load(log_dir: &str, instance: &str, period_ns: u64, now_ns: u64) -> Option<Checkpoint> {
    let text = std::fs::read_to_string(path(log_dir)).ok()?;
    let c: Checkpoint = serde_json::from_str(&text).ok()?;
    let fresh = c.captured_ns <= now_ns && now_ns - c.captured_ns < MAX_AGE.as_nanos() as u64;
    (fresh && c.instance == instance && c.period_ns == period_ns).then_some(c)
}
