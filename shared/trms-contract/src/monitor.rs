//! What the monitor shows of a running stack, as one typed snapshot: built by the local
//! monitor and by the bridge from the same samples with the same code (trms-watch), sent as
//! JSON over zenoh, and read back by a remote monitor. `trms monitor --once --json` prints it.
//!
//! Latencies are in microseconds. The flat `p50`/`p99`/`max` of a stage are over the rolling
//! window (`latency_us.window_s`), `since_start` over everything the monitor (or the bridge)
//! has seen since it attached. Every figure comes from the samples' own stamps and fields
//! (the plant's own e2e rides in each measurement, for the tick before it), so a monitor
//! costs the loop nothing.

use crate::samples::HealthV1;
use crate::topic::ServiceId;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use trms_core::Axes;

/// The snapshot format's version: a reader refuses another one instead of misreading it.
/// 2: `e2e` is the plant's own figure (command taken), and the old one is `chain`.
pub const SNAPSHOT_VERSION: u32 = 2;

/// The whole view of one stack at one moment.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Snapshot {
    pub version: u32,
    pub instance: String,
    /// The last tick (measurement seq) seen; 0 before the first.
    pub tick: u64,
    /// Simulated / run time of `tick`, s.
    pub t_s: f64,
    /// The loop's period, s.
    pub dt_s: f64,
    /// The plant's end-of-run marker was seen: the figures are final.
    pub ended: bool,
    pub services: BTreeMap<ServiceId, ServiceHealth>,
    /// Measured angles of `tick`, rad (None before the first measurement).
    pub angles: Option<Axes<f64>>,
    /// The controller's (unfiltered) reference at its last command, rad.
    pub reference: Option<Axes<f64>>,
    /// The duty the plant applied at `tick`.
    pub duty: Option<Axes<f64>>,
    /// The duty of the controller's last command.
    pub command_duty: Option<Axes<f64>>,
    /// The plant is not following the controller's commands for at least
    /// `[stack] max_missed_commands` ticks: its safe state (or the ramp back out of it).
    pub safe_state: bool,
    /// The latest episodes, oldest first (at most [`EPISODES_KEPT`]).
    pub episodes: Vec<EpisodeView>,
    /// Episodes since the monitor attached (also those no longer in `episodes`).
    pub episodes_total: u64,
    pub latency_us: LatencyView,
    /// The plant's e2e deadline misses (command arrival later than the budget), as its last
    /// health report counts them (since that plant process started).
    pub deadline_misses: u64,
    /// Samples of each loop topic the monitor itself did not get (its own overflow or a
    /// stack that skipped them), by seq gap, since it attached.
    pub not_seen: NotSeen,
    pub stamps: Stamps,
}

/// Episodes a snapshot carries.
pub const EPISODES_KEPT: usize = 16;

/// Clocks of a snapshot, for its age at the display.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Stamps {
    /// When the plant published measurement `tick` (the source's monotonic clock, ns).
    pub tick_published_ns: u64,
    /// When the snapshot was built (the source's monotonic clock, ns).
    pub built_ns: u64,
    /// The same moment on the source's wall clock (ns since the Unix epoch): a remote
    /// monitor's age of the snapshot is `built_ns - tick_published_ns` plus its own wall
    /// clock minus this (exact on one machine, as good as the clocks' sync across two).
    pub built_unix_ns: u64,
}

impl Stamps {
    /// The age of the snapshot's tick at wall-clock time `now_unix_ns`, ns.
    pub fn age_ns(&self, now_unix_ns: u64) -> u64 {
        self.built_ns.saturating_sub(self.tick_published_ns)
            + now_unix_ns.saturating_sub(self.built_unix_ns)
    }
}

#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct NotSeen {
    pub measurement: u64,
    pub estimate: u64,
    pub command: u64,
}

/// One service as its health reports (and its process) show it.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct ServiceHealth {
    /// Reported within the last [`HEALTH_STALE_MS`] and (locally) its process exists.
    pub alive: bool,
    /// Restarts: the supervisor's count where the run records it (`restarts.json` of
    /// `trms run`), else the changes of its pid seen since the monitor attached.
    pub restarts: u32,
    pub pid: Option<u32>,
    /// The last tick it handled, as it reported.
    pub last_seq: Option<u64>,
    pub processed: u64,
    /// Inputs it missed or lost (its own count: missing commands at the plant, estimates
    /// without a command at the observer, ...).
    pub missing: u64,
    pub deadline_misses: u64,
    /// Age of its last report, ms (None: no report yet).
    pub report_age_ms: Option<f64>,
}

/// A service whose last report is older than this is not alive (reports come once a second).
pub const HEALTH_STALE_MS: u64 = 2500;

/// Why the plant stopped following the controller.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum EpisodeCause {
    /// Commands for some of these ticks never came (the controller stalled or died).
    CommandsMissing,
    /// The commands came but the plant did not apply them (late, invalid, an I/O failure).
    CommandsNotApplied,
    /// The plant restarted (a jump in its ticks): rotors off until it follows again.
    PlantRestart,
}

impl EpisodeCause {
    pub fn name(self) -> &'static str {
        match self {
            EpisodeCause::CommandsMissing => "commands missing",
            EpisodeCause::CommandsNotApplied => "commands not applied",
            EpisodeCause::PlantRestart => "plant restart",
        }
    }
}

/// One stretch in which the plant did not follow the controller's commands.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct EpisodeView {
    pub cause: EpisodeCause,
    /// First tick whose applied duty was not the controller's command.
    pub from_tick: u64,
    /// The tick at which it counted as the safe state (`max_missed_commands` ticks in).
    pub safe_tick: u64,
    /// First tick at which the plant applied the controller's command again (None: still
    /// in it).
    pub back_tick: Option<u64>,
    /// Commands of the episode's ticks that never came.
    pub missing_commands: u64,
}

impl EpisodeView {
    /// Length in ticks, up to `now_tick` while it lasts.
    pub fn ticks(&self, now_tick: u64) -> u64 {
        self.back_tick
            .unwrap_or(now_tick)
            .saturating_sub(self.from_tick)
    }
}

/// Percentiles of one latency, us.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Pcts {
    pub count: u64,
    pub p50: f64,
    pub p99: f64,
    pub max: f64,
    /// Samples over the stage's budget (`[stack.deadlines_us]`).
    pub over_budget: u64,
}

/// One stage: over the rolling window (flat) and since start.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct StageLatency {
    pub count: u64,
    pub p50: f64,
    pub p99: f64,
    pub max: f64,
    pub over_budget: u64,
    pub budget_us: f64,
    pub since_start: Pcts,
}

/// The latencies the samples' stamps show.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct LatencyView {
    pub window_s: f64,
    /// The tick's schedule to the plant's taking of its command: the plant's own e2e, the
    /// loop's deadline (each measurement carries the previous tick's).
    pub e2e: StageLatency,
    /// The tick's schedule to the controller's publish of its command (e2e without the last
    /// hop: the command's transfer and the plant's wake-up).
    pub chain: StageLatency,
    /// The plant's wake-up lateness.
    pub wake: StageLatency,
    /// Measurement publish to estimate publish, less the observer's compute.
    pub hop_plant_observer: StageLatency,
    /// Estimate publish to command publish, less the controller's compute.
    pub hop_observer_controller: StageLatency,
    pub observer_compute: StageLatency,
    pub levant_compute: StageLatency,
    pub controller_compute: StageLatency,
}

/// The stages in display order.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Stage {
    E2e,
    Chain,
    Wake,
    HopPlantObserver,
    HopObserverController,
    ObserverCompute,
    LevantCompute,
    ControllerCompute,
}

impl Stage {
    pub const ALL: [Stage; 8] = [
        Stage::E2e,
        Stage::Chain,
        Stage::Wake,
        Stage::HopPlantObserver,
        Stage::HopObserverController,
        Stage::ObserverCompute,
        Stage::LevantCompute,
        Stage::ControllerCompute,
    ];
    pub fn name(self) -> &'static str {
        match self {
            Stage::E2e => "e2e",
            Stage::Chain => "chain",
            Stage::Wake => "wake",
            Stage::HopPlantObserver => "hop plant>observer",
            Stage::HopObserverController => "hop observer>controller",
            Stage::ObserverCompute => "observer compute",
            Stage::LevantCompute => "levant compute",
            Stage::ControllerCompute => "controller compute",
        }
    }
}

impl LatencyView {
    pub fn get(&self, s: Stage) -> &StageLatency {
        match s {
            Stage::E2e => &self.e2e,
            Stage::Chain => &self.chain,
            Stage::Wake => &self.wake,
            Stage::HopPlantObserver => &self.hop_plant_observer,
            Stage::HopObserverController => &self.hop_observer_controller,
            Stage::ObserverCompute => &self.observer_compute,
            Stage::LevantCompute => &self.levant_compute,
            Stage::ControllerCompute => &self.controller_compute,
        }
    }
    pub fn get_mut(&mut self, s: Stage) -> &mut StageLatency {
        match s {
            Stage::E2e => &mut self.e2e,
            Stage::Chain => &mut self.chain,
            Stage::Wake => &mut self.wake,
            Stage::HopPlantObserver => &mut self.hop_plant_observer,
            Stage::HopObserverController => &mut self.hop_observer_controller,
            Stage::ObserverCompute => &mut self.observer_compute,
            Stage::LevantCompute => &mut self.levant_compute,
            Stage::ControllerCompute => &mut self.controller_compute,
        }
    }
}

/// A service's health report as the bridge forwards it (JSON of a [`HealthV1`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct HealthReport {
    pub service: ServiceId,
    pub pid: u32,
    /// The report's own count.
    pub seq: u64,
    pub processed: u64,
    pub last_seq: u64,
    pub deadline_misses: u64,
    pub missing: u64,
    /// When it was published (the stack's monotonic clock, ns).
    pub published_ns: u64,
}

impl HealthReport {
    /// None for a service code this version does not know.
    pub fn from_sample(h: &HealthV1) -> Option<Self> {
        Some(Self {
            service: h.service()?,
            pid: h.pid,
            seq: h.stamp.seq,
            processed: h.processed,
            last_seq: h.last_seq,
            deadline_misses: h.deadline_misses,
            missing: h.missing,
            published_ns: h.stamp.published_ns,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_snapshot_round_trips_through_json_with_the_documented_fields() {
        let mut services = BTreeMap::new();
        services.insert(
            ServiceId::Plant,
            ServiceHealth {
                alive: true,
                restarts: 2,
                ..Default::default()
            },
        );
        let s = Snapshot {
            version: SNAPSHOT_VERSION,
            instance: "rig1".into(),
            tick: 42,
            t_s: 0.042,
            dt_s: 0.001,
            ended: false,
            services,
            angles: Some(Axes::new(0.1, -0.2)),
            reference: Some(Axes::new(0.0, 0.0)),
            duty: Some(Axes::new(0.3, 0.4)),
            command_duty: None,
            safe_state: false,
            episodes: vec![],
            episodes_total: 0,
            latency_us: LatencyView::default(),
            deadline_misses: 3,
            not_seen: NotSeen::default(),
            stamps: Stamps::default(),
        };
        let j = serde_json::to_value(&s).unwrap();
        assert_eq!(j["services"]["plant"]["restarts"], 2);
        assert_eq!(j["angles"]["v"], -0.2);
        assert!(j["latency_us"]["e2e"]["p99"].is_number());
        assert_eq!(serde_json::from_value::<Snapshot>(j).unwrap(), s);
    }

    #[test]
    fn the_age_adds_the_sources_delay_and_the_transfer() {
        let st = Stamps {
            tick_published_ns: 1_000,
            built_ns: 3_000,
            built_unix_ns: 10_000,
        };
        assert_eq!(st.age_ns(10_500), 2_000 + 500);
        assert_eq!(
            st.age_ns(9_000),
            2_000,
            "a clock behind counts as no transfer"
        );
    }
}
