//! The safe state's ramps and the restart times against the fault report's recovery: the
//! loop in-process (the core's step functions, the plant's gate) through one outage of a
//! stopped or killed service, judged exactly as a run's episodes are.
//!
//! Why the rotors ramp down slowly: near hover the main rotor takes 1.43 s (`T_mr`) to follow
//! its duty, so a fast ramp to zero during a 0.1-0.4 s outage (a stopped or restarted
//! service) removes thrust the rotor then needs seconds to rebuild, and the beam sags out of
//! its band after the service is back. A ramp of 0.5 duty/s barely moves the rotor over such
//! an outage and still takes it down: the main rotor falls to a tenth of its hover input
//! 0.84 s later than after a step to zero (3.97 s against 3.13 s).

use super::report;
use trms_contract::stack::StackSection;
use trms_contract::summary::Episode;
use trms_core::axes::Axes;
use trms_core::config::Config;
use trms_core::control::{Command, Controller, LawKind};
use trms_core::gate::{Gate, GateConfig, GateEvent};
use trms_core::observer::{Estimate, Observer};
use trms_core::plant::{Plant, Sensor};
use trms_core::reference::RefSample;
use trms_core::scenario::{Scenario, ScenarioName};
use trms_core::sim::{build_loop, build_observer, TickRecord, TrajectoryRow};

/// When the outage starts: 3 s of band before it, a hold the loop has settled into.
const FAULT_TICK: u64 = 20_000;

/// Ramps in duty/s.
fn gate_config(down_per_s: f64, out_per_s: f64, dt: f64) -> GateConfig {
    GateConfig {
        max_missed: StackSection::default().max_missed_commands,
        ramp_out_per_tick: out_per_s * dt,
        ramp_down_per_tick: down_per_s * dt,
    }
}

/// The service stopped over the outage.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Stopped {
    /// Its state frozen, the plant and the observer running on.
    Controller,
    /// Both it and the controller (no estimate, no command) stand still; it comes back
    /// through its restart after a gap.
    Observer,
    /// Killed: a new observer process from the first measurement after the outage (the
    /// controller restarted too if the gap in its estimates exceeds the stage's limit).
    ObserverKilled,
    /// Killed: the rig's watchdog holds the rotors at zero until a new plant process resumes
    /// in its safe state; observer and controller see a gap in the measurements.
    PlantKilled,
}

/// The stages and the gate of the in-process loop.
struct Stages {
    gate_cfg: GateConfig,
    gate: Gate,
    observer: Observer,
    controller: Controller,
    /// Command k-1, for the plant's tick k.
    sent: Option<Command>,
}

impl Stages {
    /// The stopped service is back after `outage` ticks, as the stack brings it back.
    fn come_back(&mut self, stopped: Stopped, outage: u64, cfg: &Config) {
        // A gap in the estimates longer than the stage's limit restarts the controller.
        let gap = outage > trms_runtime::stage::GAP_RESTART_TICKS;
        match stopped {
            Stopped::Controller => {}
            Stopped::Observer => self.observer.restart_after_gap(outage),
            Stopped::ObserverKilled => {
                self.observer = build_observer(cfg).unwrap();
                if gap {
                    self.controller.restart();
                }
            }
            Stopped::PlantKilled => {
                // The new process: safe until fresh commands, its counters resumed.
                self.gate = Gate::resumed(self.gate_cfg, *self.gate.counters());
                self.sent = None;
                self.observer.restart_after_gap(outage);
                if gap {
                    self.controller.restart();
                }
            }
        }
    }
}

/// What the plant records of a gate's event.
fn record(episodes: &mut Vec<Episode>, event: Option<GateEvent>) {
    match event {
        Some(GateEvent::Entered {
            cause,
            tick,
            last_valid_tick,
            detection_ticks,
        }) => episodes.push(Episode {
            last_valid_tick,
            entry_tick: tick,
            detection_ticks,
            exit_tick: None,
            cause,
        }),
        Some(GateEvent::Left { tick, .. }) => {
            if let Some(e) = episodes.last_mut() {
                e.exit_tick = Some(tick);
            }
        }
        None => {}
    }
}

/// `stabilize` with `stopped` out over `outage` ticks from [`FAULT_TICK`], then 5 s more;
/// the trajectory and the gate's episodes, as a run's logger and plant record them.
fn outage_run(
    gate: GateConfig,
    stopped: Stopped,
    outage: u64,
) -> (Vec<TrajectoryRow>, Vec<Episode>) {
    let cfg = Config::default();
    let model = cfg.model().unwrap();
    let scenario = Scenario::new(ScenarioName::Stabilize, &model);
    let (observer, controller) = build_loop(&cfg, &scenario, LawKind::SmdoSmc).unwrap();
    let dt = cfg.loop_.dt();
    let substep = dt / f64::from(cfg.loop_.plant_substeps);
    let mut plant = Plant::new(model, &scenario.x0, scenario.faults, substep);
    let mut sensor = Sensor::new(cfg.sensor);
    let mut st = Stages {
        gate_cfg: gate,
        gate: Gate::new(gate),
        observer,
        controller,
        sent: None,
    };
    let (start, end) = (FAULT_TICK, FAULT_TICK + outage);
    let (mut rows, mut episodes) = (Vec::new(), Vec::new());
    let mut last: Option<(RefSample, Command)> = None;
    let mut estimate = Estimate::default();
    for k in 0..end + 5_000 {
        let out = (start..end).contains(&k);
        if k == end {
            st.come_back(stopped, outage, &cfg);
        }
        // Tick k applies command k-1, if the controller sent it. (While the plant is dead
        // its gate goes on counting misses: its safe-state entry stands for the restart's
        // outage, which the soak pairs with the kill the same way.)
        st.gate.begin(k.wrapping_sub(1));
        if let Some(c) = st.sent.take() {
            st.gate.offer(k - 1, c.duty);
        }
        let decision = st.gate.decide(k);
        record(&mut episodes, decision.event);
        // A dead plant drives nothing: its rig's watchdog holds the rotors at zero.
        let applied = if out && stopped == Stopped::PlantKilled {
            Axes::splat(0.0)
        } else {
            decision.duty
        };
        let truth = plant.state();
        let measurement = sensor.measure(&truth, applied);
        if !(out && stopped != Stopped::Controller) {
            estimate = st.observer.step(&measurement, last.map(|(_, c)| c.delta1));
        }
        if !out {
            let (r, c) = st.controller.step(k, &estimate);
            st.controller.after_output();
            (st.sent, last) = (Some(c), Some((r, c)));
        }
        let (reference, command) = last.unwrap();
        rows.push(TrajectoryRow::from(&TickRecord {
            k,
            t_s: k as f64 * dt,
            reference,
            truth,
            measurement,
            estimate,
            command,
            applied,
        }));
        plant.advance(applied, dt);
    }
    (rows, episodes)
}

/// How long after the outage the loop took to settle back into its band, s.
fn settled_after(gate: GateConfig, stopped: Stopped, outage: u64) -> f64 {
    let (rows, episodes) = outage_run(gate, stopped, outage);
    assert_eq!(episodes.len(), 1, "one outage, one episode: {episodes:?}");
    let rep = report(&episodes, &rows, Config::default().loop_.dt());
    rep.per_episode[0]
        .settled_s
        .expect("settles within the horizon")
}

#[test]
fn with_the_default_ramps_a_stopped_service_leaves_the_loop_in_its_band() {
    let s = StackSection::default();
    let dt = Config::default().loop_.dt();
    let gate = gate_config(s.safe_ramp_down_per_s, s.safe_ramp_per_s, dt);
    // The soak's stops last 100-400 ms.
    for stopped in [Stopped::Controller, Stopped::Observer] {
        for outage in [100, 250, 400] {
            let settled = settled_after(gate, stopped, outage);
            assert_eq!(settled, 0.0, "{stopped:?} stopped for {outage} ticks");
        }
    }
    // A killed observer is back in 35-60 ticks; a killed plant in 42-52 (the rotors off).
    for (stopped, outage) in [(Stopped::ObserverKilled, 60), (Stopped::PlantKilled, 55)] {
        let settled = settled_after(gate, stopped, outage);
        assert_eq!(settled, 0.0, "{stopped:?}, back after {outage} ticks");
    }
}

#[test]
fn a_fast_ramp_to_zero_or_a_long_plant_restart_sags_the_beam_out_of_its_band() {
    let dt = Config::default().loop_.dt();
    let settled = settled_after(gate_config(5.0, 5.0, dt), Stopped::Controller, 250);
    assert!(settled > 1.0, "settled after {settled} s");
    // A plant restart of 150 ticks (the rotors off): about what one under systemd took in
    // the container (139). With pitch Lambda 0.3, 100 ticks (the restart before its lead and
    // backoff were cut) already sagged out; with 0.6 it is 150.
    let s = StackSection::default();
    let gate = gate_config(s.safe_ramp_down_per_s, s.safe_ramp_per_s, dt);
    let settled = settled_after(gate, Stopped::PlantKilled, 150);
    assert!(settled > 1.0, "settled after {settled} s");
}
