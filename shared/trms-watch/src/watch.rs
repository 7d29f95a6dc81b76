//! The monitor's model of a running stack: fed every sample it gets (in any order within a
//! poll), it keeps the latencies, the services' health, the safe state and the charts, and
//! builds the [`Snapshot`]. The local monitor and the bridge run this same code.

use crate::board::Board;
use crate::chart::{Chart, Joiner};
use crate::safe::{Change, SafeTracker};
use crate::window::Rolling;
use trms_contract::monitor::{
    HealthReport, LatencyView, NotSeen, Snapshot, Stage, Stamps, SNAPSHOT_VERSION,
};
use trms_contract::samples::{CommandV2, EstimateV2, HealthV1, MeasurementV2};
use trms_contract::stack::StackConfig;
use trms_contract::summary::Seqs;
use trms_contract::topic::ServiceId;
use trms_core::Axes;

/// What the model needs from the stack's configuration, and how it shows it.
#[derive(Debug, Clone)]
pub struct WatchConfig {
    pub instance: String,
    pub dt_s: f64,
    pub max_missed_commands: u32,
    /// Budgets per stage, ns (the stack's `[stack.deadlines_us]`).
    pub budgets_ns: [u64; 8],
    pub window_s: u32,
    pub chart_span_s: f64,
    /// A chart point every this many ticks.
    pub chart_decimation: u64,
    pub services: Vec<ServiceId>,
    /// On the stack's machine: processes can be checked, clocks compared.
    pub local: bool,
}

impl WatchConfig {
    pub fn from_stack(cfg: &StackConfig, local: bool) -> Self {
        let d = &cfg.stack.deadlines_us;
        let us = |x: u64| x * 1000;
        let mut services = ServiceId::CORE.to_vec();
        if !cfg.stack.logger {
            services.retain(|s| *s != ServiceId::Logger);
        }
        if cfg.bridge.enabled {
            services.push(ServiceId::Bridge);
        }
        let dt_s = cfg.core.loop_.dt();
        Self {
            instance: cfg.stack.instance.clone(),
            dt_s,
            max_missed_commands: cfg.stack.max_missed_commands,
            budgets_ns: [
                us(d.e2e),
                us(d.e2e),
                us(d.wake),
                us(d.hop),
                us(d.hop),
                us(d.observer),
                us(d.levant),
                us(d.controller),
            ],
            window_s: 10,
            chart_span_s: 10.0,
            // About 100 points a second, whatever the loop's rate.
            chart_decimation: ((0.01 / dt_s).round() as u64).max(1),
            services,
            local,
        }
    }
}

const HOPS: usize = 4096;

/// Stamps of one tick for the hops (whichever sample comes second records the hop).
#[derive(Clone, Copy)]
struct Hop {
    seq: u64,
    meas_pub: u64,
    est_pub: u64,
    est_compute: u64,
    cmd_pub: u64,
    cmd_compute: u64,
}

const NO_HOP: Hop = Hop {
    seq: u64::MAX,
    meas_pub: 0,
    est_pub: 0,
    est_compute: 0,
    cmd_pub: 0,
    cmd_compute: 0,
};

pub struct Watch {
    cfg: WatchConfig,
    lat: Vec<Rolling>,
    hops: Vec<Hop>,
    safe: SafeTracker,
    pub board: Board,
    chart: Chart,
    joiner: Joiner,
    last_meas: Option<MeasurementV2>,
    last_cmd: Option<CommandV2>,
    pub measurement: Seqs,
    pub estimate: Seqs,
    pub command: Seqs,
    pub health_reports: u64,
    ended: bool,
}

fn finite(a: [f64; 2]) -> Option<Axes<f64>> {
    (a[0].is_finite() && a[1].is_finite()).then(|| Axes::new(a[0], a[1]))
}

/// The wall clock, ns since the Unix epoch.
pub fn unix_ns() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos() as u64)
}

impl Watch {
    pub fn new(cfg: WatchConfig) -> Self {
        let lat = Stage::ALL
            .iter()
            .enumerate()
            .map(|(i, _)| Rolling::new(cfg.window_s, cfg.budgets_ns[i]))
            .collect();
        Self {
            lat,
            hops: vec![NO_HOP; HOPS],
            safe: SafeTracker::new(cfg.max_missed_commands),
            board: Board::new(&cfg.services, cfg.local),
            chart: Chart::new(cfg.chart_span_s),
            joiner: Joiner::new(cfg.chart_decimation, cfg.dt_s),
            last_meas: None,
            last_cmd: None,
            measurement: Seqs::default(),
            estimate: Seqs::default(),
            command: Seqs::default(),
            health_reports: 0,
            ended: false,
            cfg,
        }
    }

    pub fn config(&self) -> &WatchConfig {
        &self.cfg
    }
    pub fn chart(&self) -> &Chart {
        &self.chart
    }
    pub fn ended(&self) -> bool {
        self.ended
    }
    pub fn last_measurement(&self) -> Option<&MeasurementV2> {
        self.last_meas.as_ref()
    }

    fn record(&mut self, s: Stage, now_ns: u64, value_ns: u64) {
        self.lat[s as usize].record(now_ns, value_ns);
    }

    fn hop(&mut self, seq: u64) -> &mut Hop {
        let h = &mut self.hops[(seq % HOPS as u64) as usize];
        if h.seq != seq {
            *h = Hop { seq, ..NO_HOP };
        }
        h
    }

    /// The hops of tick `seq` whose both ends are known now and were not recorded yet.
    fn hops_of(&mut self, seq: u64, now_ns: u64, new_meas: bool, new_est: bool, new_cmd: bool) {
        let h = *self.hop(seq);
        if h.meas_pub > 0 && h.est_pub > 0 && (new_meas || new_est) {
            let v = h.est_pub.saturating_sub(h.meas_pub + h.est_compute);
            self.record(Stage::HopPlantObserver, now_ns, v);
        }
        if h.est_pub > 0 && h.cmd_pub > 0 && (new_est || new_cmd) {
            let v = h.cmd_pub.saturating_sub(h.est_pub + h.cmd_compute);
            self.record(Stage::HopObserverController, now_ns, v);
        }
    }

    pub fn measurement(&mut self, m: &MeasurementV2, now_ns: u64) {
        if m.stamp.is_end_of_run() {
            self.ended = true;
            return;
        }
        let k = m.stamp.seq;
        self.measurement.see(k);
        self.record(Stage::Wake, now_ns, m.wake_late_ns);
        if m.command_e2e_ns > 0 {
            self.record(Stage::E2e, now_ns, m.command_e2e_ns);
        }
        self.safe.measurement(k, m.applied_duty);
        let h = self.hop(k);
        if h.meas_pub == 0 {
            h.meas_pub = m.stamp.published_ns;
            self.hops_of(k, now_ns, true, false, false);
        }
        if let Some(p) = self.joiner.measurement(m) {
            self.chart.push(p);
        }
        if self.last_meas.is_none_or(|l| k >= l.stamp.seq) {
            self.last_meas = Some(*m);
        }
    }

    pub fn estimate(&mut self, e: &EstimateV2, now_ns: u64) {
        if e.stamp.is_end_of_run() {
            return;
        }
        let k = e.stamp.seq;
        self.estimate.see(k);
        self.record(Stage::ObserverCompute, now_ns, e.observer_compute_ns);
        self.record(Stage::LevantCompute, now_ns, e.levant_compute_ns);
        let h = self.hop(k);
        if h.est_pub == 0 {
            h.est_pub = e.stamp.published_ns;
            h.est_compute = e.observer_compute_ns;
            self.hops_of(k, now_ns, false, true, false);
        }
    }

    pub fn command(&mut self, c: &CommandV2, now_ns: u64) {
        if c.stamp.is_end_of_run() {
            return;
        }
        let k = c.stamp.seq;
        self.command.see(k);
        self.safe.command(k, c.duty);
        // A rogue publisher's command (invalid, or without a schedule) says nothing about the
        // loop's latency; the controller's first command of a tick is the one that counts.
        let valid = c.duty.iter().all(|d| d.is_finite() && d.abs() <= 1.0);
        let h = self.hop(k);
        if h.cmd_pub == 0 && valid && c.stamp.scheduled_ns > 0 {
            h.cmd_pub = c.stamp.published_ns;
            h.cmd_compute = c.controller_compute_ns;
            self.record(Stage::ControllerCompute, now_ns, c.controller_compute_ns);
            let chain = c.stamp.published_ns.saturating_sub(c.stamp.scheduled_ns);
            self.record(Stage::Chain, now_ns, chain);
            self.hops_of(k, now_ns, false, false, true);
        }
        if let Some(p) = self.joiner.command(c) {
            self.chart.push(p);
        }
        if self.last_cmd.is_none_or(|l| k >= l.stamp.seq) {
            self.last_cmd = Some(*c);
        }
    }

    /// A health report; its forwardable form (None: a service this version does not know).
    pub fn health(&mut self, h: &HealthV1) -> Option<HealthReport> {
        let r = HealthReport::from_sample(h)?;
        self.health_reports += 1;
        self.board.report(r);
        Some(r)
    }

    /// After each poll: judges the ticks that can be judged; `changes` hears of episodes.
    pub fn after_poll(&mut self, changes: impl FnMut(Change)) {
        self.safe.judge(changes);
    }

    pub fn latency(&mut self, now_ns: u64) -> LatencyView {
        let mut v = LatencyView {
            window_s: self.lat[0].window_s(),
            ..Default::default()
        };
        for s in Stage::ALL {
            *v.get_mut(s) = self.lat[s as usize].summary(now_ns);
        }
        v
    }

    /// The whole view now (`now_ns`: this machine's monotonic clock).
    pub fn snapshot(&mut self, now_ns: u64) -> Snapshot {
        let m = self.last_meas;
        let c = self.last_cmd;
        let tick = m.map_or(0, |m| m.stamp.seq);
        Snapshot {
            version: SNAPSHOT_VERSION,
            instance: self.cfg.instance.clone(),
            tick,
            t_s: tick as f64 * self.cfg.dt_s,
            dt_s: self.cfg.dt_s,
            ended: self.ended,
            services: self.board.view(now_ns),
            angles: m.and_then(|m| finite(m.angle)),
            reference: c.and_then(|c| finite(c.ref_raw)),
            duty: m.and_then(|m| finite(m.applied_duty)),
            command_duty: c.and_then(|c| finite(c.duty)),
            safe_state: self.safe.safe_state(),
            episodes: self.safe.episodes(),
            episodes_total: self.safe.total(),
            latency_us: self.latency(now_ns),
            deadline_misses: self
                .board
                .last(ServiceId::Plant)
                .map_or(0, |r| r.deadline_misses),
            not_seen: NotSeen {
                measurement: self.measurement.missed,
                estimate: self.estimate.missed,
                command: self.command.missed,
            },
            stamps: Stamps {
                tick_published_ns: m.map_or(0, |m| m.stamp.published_ns),
                built_ns: now_ns,
                built_unix_ns: unix_ns(),
            },
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use trms_contract::samples::Stamp;

    fn stamp(k: u64, published_ns: u64) -> Stamp {
        Stamp {
            seq: k,
            scheduled_ns: (k + 1) * 1_000_000,
            published_ns,
        }
    }

    #[test]
    fn the_snapshot_shows_what_the_samples_say() {
        let cfg = WatchConfig::from_stack(&StackConfig::default(), false);
        let mut w = Watch::new(cfg);
        for k in 0..500u64 {
            let t = (k + 1) * 1_000_000;
            let m = MeasurementV2 {
                stamp: stamp(k, t + 20_000),
                angle: [0.1, -0.2],
                applied_duty: if k == 0 { [0.0; 2] } else { [0.3, 0.4] },
                wake_late_ns: 15_000,
                // Command k-1 taken 130 us after its tick (none before the first).
                command_e2e_ns: if k == 0 { 0 } else { 130_000 },
                ..Default::default()
            };
            let e = EstimateV2 {
                stamp: stamp(k, t + 60_000),
                observer_compute_ns: 5_000,
                ..Default::default()
            };
            let c = CommandV2 {
                stamp: stamp(k, t + 100_000),
                duty: [0.3, 0.4],
                ref_raw: [0.5, 0.0],
                controller_compute_ns: 4_000,
                ..Default::default()
            };
            // Out of order within a poll: the command first.
            w.command(&c, t);
            w.estimate(&e, t);
            w.measurement(&m, t);
            w.after_poll(|c| panic!("no episode: {c:?}"));
        }
        let s = w.snapshot(501_000_000);
        assert_eq!(s.tick, 499);
        assert_eq!(s.angles, Some(Axes::new(0.1, -0.2)));
        assert_eq!(s.reference, Some(Axes::new(0.5, 0.0)));
        assert!(!s.safe_state);
        let l = &s.latency_us;
        assert_eq!(l.chain.count, 500);
        assert!((l.chain.p50 - 100.0).abs() < 1.0, "{:?}", l.chain);
        assert_eq!(l.e2e.count, 499);
        assert!((l.e2e.p50 - 130.0).abs() < 1.0, "{:?}", l.e2e);
        assert!((l.wake.p99 - 15.0).abs() < 0.2, "{:?}", l.wake);
        // 60 - 20 - 5 us, 100 - 60 - 4 us.
        assert!((l.hop_plant_observer.p50 - 35.0).abs() < 0.5, "{:?}", l);
        assert!(
            (l.hop_observer_controller.p50 - 36.0).abs() < 0.5,
            "{:?}",
            l
        );
        assert_eq!(l.hop_plant_observer.count, 500);
        assert_eq!(s.not_seen, NotSeen::default());
        assert!(w.chart().len() > 40);
    }
}
