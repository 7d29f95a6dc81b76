//! The closed loop in-process, tick by tick, exactly as the multi-process stack runs it:
//!
//! ```text
//! tick k:  plant applies command k-1 (zero before the first), samples Measurement k
//!          observer(Measurement k, delta1 of command k-1)  -> Estimate k
//!          controller(k, Estimate k)                       -> Command k
//!          plant integrates [t_k, t_k+1) under the duty it applied at tick k
//! ```
//!
//! so command k is applied at tick k+1 (the one-sample computation delay). Every tick is
//! handed to a caller's closure (to log, write CSV, or ignore); this module does no I/O.

use crate::adapt::ThrustGain;
use crate::axes::Axes;
use crate::config::{Config, ConfigError};
use crate::control::{Command, ControlLaw, Controller, LawKind, Pid, Smc, SmdoSmc};
use crate::indices::{IndexAccumulator, Indices, Recovery, RecoveryMeter};
use crate::lti::LtiError;
use crate::model::RateState;
use crate::observer::{Estimate, Observer};
use crate::plan::Planner;
use crate::plant::{Measurement, Plant, Sensor};
use crate::reference::{RefSample, ReferenceGenerator};
use crate::scenario::Scenario;
use thiserror::Error;

#[derive(Debug, Error)]
pub enum SimError {
    #[error(transparent)]
    Config(#[from] ConfigError),
    /// As [`ConfigError::Params`]: the cause in the message, not as a source.
    #[error("filter design: {0}")]
    Lti(LtiError),
    #[error("duration must be positive and at most {MAX_DURATION_S} s (a day), got {0}")]
    Duration(f64),
}

impl From<LtiError> for SimError {
    fn from(e: LtiError) -> Self {
        SimError::Lti(e)
    }
}

/// The longest in-process run: a day of simulated time (86.4 M ticks at 1 kHz, minutes of
/// CPU). A longer one is a typo, not a run anybody waits for.
pub const MAX_DURATION_S: f64 = 86_400.0;

/// Everything known about one tick.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TickRecord {
    pub k: u64,
    pub t_s: f64,
    pub reference: RefSample,
    /// True plant state at t_k.
    pub truth: RateState,
    pub measurement: Measurement,
    pub estimate: Estimate,
    /// Command k (applied at tick k+1).
    pub command: Command,
    /// Duty applied over [t_k, t_k+1) (command k-1).
    pub applied: Axes<f64>,
}

/// Builds the observer of a run from the configuration, on the controller's model (`[model]`
/// over `[plant]`): what the observer service runs.
pub fn build_observer(cfg: &Config) -> Result<Observer, SimError> {
    cfg.validate()?;
    Ok(Observer::new(
        cfg.controller_model()?,
        cfg.observer,
        cfg.loop_.dt(),
    )?)
}

/// Builds the observer and the controller of a run from the configuration: the one place
/// where configuration becomes step functions, shared with the services. Both use the
/// controller's model (`[model]` over `[plant]`); only the simulated plant uses the truth.
pub fn build_loop(
    cfg: &Config,
    scenario: &Scenario,
    law: LawKind,
) -> Result<(Observer, Controller), SimError> {
    let observer = build_observer(cfg)?;
    let model = cfg.controller_model()?;
    let dt = cfg.loop_.dt();
    let reference =
        ReferenceGenerator::new(scenario.shape, cfg.reference.prefilter_omega_rad_s, dt)?;
    let control_law = match law {
        LawKind::SmdoSmc => {
            ControlLaw::SmdoSmc(SmdoSmc::new(model, cfg.actuator, cfg.smdo_smc, dt)?)
        }
        LawKind::Pid => ControlLaw::Pid(Pid::new(model, cfg.actuator, cfg.pid, dt)),
        LawKind::Smc => ControlLaw::Smc(Smc::new(model, cfg.actuator, cfg.smc, dt)),
    };
    let controller = Controller::new(reference, control_law);
    let controller = if law == LawKind::SmdoSmc && cfg.plan.enabled {
        let planned = controller.with_planner(Planner::new(model, cfg.actuator, &cfg.plan, dt));
        if cfg.adapt.enabled {
            let gain = ThrustGain::new(cfg.adapt, cfg.observer.smdo_gamma_s, dt)?;
            planned.with_thrust_gain(gain, model)
        } else {
            planned
        }
    } else {
        controller
    };
    Ok((observer, controller))
}

/// One row of `trajectory.csv`: the schema shared by `trms sim` and the logger service, so
/// the two files can be compared column by column.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct TrajectoryRow {
    pub t: f64,
    pub seq: u64,
    /// Raw reference (what the indices compare against), rad.
    pub ref_raw_h: f64,
    pub ref_raw_v: f64,
    /// Smoothed reference x1d fed to the controller, rad.
    pub ref_h: f64,
    pub ref_v: f64,
    /// Measured (quantized) angles, rad.
    pub a_h: f64,
    pub a_v: f64,
    /// True angles (simulation only; NaN on hardware), rad.
    pub a_h_true: f64,
    pub a_v_true: f64,
    /// True rates (simulation only), rad/s.
    pub omega_h_true: f64,
    pub omega_v_true: f64,
    /// Estimated rates, rad/s.
    pub omega_h_est: f64,
    pub omega_v_est: f64,
    /// Estimated filtered rotor inputs x3, duty.
    pub u_hh_est: f64,
    pub u_vv_est: f64,
    /// SMDO disturbance estimate v_eq_hat (estimates -d), rad/s^2.
    pub dist_h: f64,
    pub dist_v: f64,
    /// Virtual control of command k, N.
    pub delta1_h: f64,
    pub delta1_v: f64,
    /// Duty applied over [t_k, t_k+1).
    #[serde(rename = "U_h")]
    pub u_h: f64,
    #[serde(rename = "U_v")]
    pub u_v: f64,
    /// Duty of command k (applied at tick k+1).
    pub cmd_h: f64,
    pub cmd_v: f64,
}

impl From<&TickRecord> for TrajectoryRow {
    fn from(r: &TickRecord) -> Self {
        Self {
            t: r.t_s,
            seq: r.k,
            ref_raw_h: r.reference.raw.h,
            ref_raw_v: r.reference.raw.v,
            ref_h: r.reference.pos.h,
            ref_v: r.reference.pos.v,
            a_h: r.measurement.angle.h,
            a_v: r.measurement.angle.v,
            a_h_true: r.truth.angle.h,
            a_v_true: r.truth.angle.v,
            omega_h_true: r.truth.rate.h,
            omega_v_true: r.truth.rate.v,
            omega_h_est: r.estimate.rate.h,
            omega_v_est: r.estimate.rate.v,
            u_hh_est: r.estimate.rotor.h,
            u_vv_est: r.estimate.rotor.v,
            dist_h: r.estimate.disturbance.h,
            dist_v: r.estimate.disturbance.v,
            delta1_h: r.command.delta1.h,
            delta1_v: r.command.delta1.v,
            u_h: r.applied.h,
            u_v: r.applied.v,
            cmd_h: r.command.duty.h,
            cmd_v: r.command.duty.v,
        }
    }
}

/// The summary of one closed-loop run.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RunSummary {
    pub cycles: u64,
    pub indices: Indices,
    /// Whether any state became non-finite (the run then stops early).
    pub diverged: bool,
    /// The largest |angle| of the true state per axis, rad.
    pub max_abs_angle: Axes<f64>,
    /// With a scheduled fault: how the run rode out the first one (band 0.05 rad).
    pub recovery: Option<Recovery>,
    /// The thrust gain the controller estimated by the run's end ([`crate::adapt`]), if it
    /// estimates one.
    pub thrust_gain: Option<Axes<f64>>,
}

/// The band of [`RunSummary::recovery`], rad.
pub const RECOVERY_BAND_RAD: f64 = 0.05;

/// Runs ticks `0..=duration/dt` (so a 50 s run includes t = 50 s, as the paper's indices do).
pub fn run_closed_loop(
    cfg: &Config,
    scenario: &Scenario,
    law: LawKind,
    duration_s: f64,
    on_tick: impl FnMut(&TickRecord),
) -> Result<RunSummary, SimError> {
    let built = build_loop(cfg, scenario, law)?;
    run_built_loop(built, cfg, scenario, duration_s, on_tick)
}

/// [`run_closed_loop`] with the observer and the controller of [`build_loop`] as the caller
/// prepared them: e.g. with the planner's iterations on a worker thread
/// ([`Controller::solve_plan_on_worker`]), bit for bit the same run on two cores.
pub fn run_built_loop(
    (mut observer, mut controller): (Observer, Controller),
    cfg: &Config,
    scenario: &Scenario,
    duration_s: f64,
    mut on_tick: impl FnMut(&TickRecord),
) -> Result<RunSummary, SimError> {
    if !(duration_s > 0.0 && duration_s <= MAX_DURATION_S) {
        return Err(SimError::Duration(duration_s));
    }
    let model = cfg.model()?;
    let dt = cfg.loop_.dt();
    let faults = scenario.faults.overlay(&cfg.faults);
    let mut plant = Plant::new(
        model,
        &scenario.x0,
        faults,
        dt / f64::from(cfg.loop_.plant_substeps),
    );
    let mut sensor = Sensor::new(cfg.sensor);
    let every = (cfg.indices.sample_period_s / dt).round() as u64;
    let mut acc = IndexAccumulator::new(
        dt,
        every,
        cfg.indices.settle_window_s,
        cfg.actuator.duty_min,
        cfg.actuator.duty_max,
    );
    let last = (duration_s / dt).round() as u64;
    let mut recovery = first_fault_start(&faults).map(|t| RecoveryMeter::new(t, RECOVERY_BAND_RAD));
    let mut max_abs_angle = Axes::splat(0.0);
    let mut prev: Option<Command> = None;
    let mut diverged = false;
    let mut cycles = 0;
    for k in 0..=last {
        let applied = prev.map_or(Axes::splat(0.0), |c| c.duty);
        let truth = plant.state();
        let measurement = sensor.measure(&truth, applied);
        let estimate = observer.step(&measurement, prev.map(|c| c.delta1));
        let (reference, command) = controller.step(k, &estimate);
        controller.after_output();
        acc.push(k, reference.raw, truth.angle, applied);
        if let Some(r) = &mut recovery {
            r.push(k as f64 * dt, reference.raw - truth.angle);
        }
        max_abs_angle = max_abs_angle.zip(truth.angle.map(f64::abs), f64::max);
        on_tick(&TickRecord {
            k,
            t_s: k as f64 * dt,
            reference,
            truth,
            measurement,
            estimate,
            command,
            applied,
        });
        cycles += 1;
        if !(truth.angle.is_finite() && truth.rate.is_finite()) {
            diverged = true;
            break;
        }
        plant.advance(applied, dt);
        prev = Some(command);
    }
    Ok(RunSummary {
        cycles,
        indices: acc.finish(),
        diverged,
        max_abs_angle: if diverged {
            Axes::splat(f64::INFINITY)
        } else {
            max_abs_angle
        },
        recovery: recovery.map(|r| r.finish()),
        thrust_gain: controller.thrust_gain(),
    })
}

/// Start of the earliest scheduled fault, if any.
fn first_fault_start(f: &crate::plant::Faults) -> Option<f64> {
    [
        f.main_thrust_loss.map(|l| l.start_s),
        f.tail_thrust_loss.map(|l| l.start_s),
        f.pitch_load.map(|l| l.start_s),
        f.yaw_load.map(|l| l.start_s),
    ]
    .into_iter()
    .flatten()
    .reduce(f64::min)
}

/// Open-loop simulation of recorded inputs: `inputs[i] = (t_i, duty)` held from `t_i` to
/// `t_{i+1}`; returns the state at each `t_i` (the first is `x0` at `t_0`).
pub fn run_open_loop(
    cfg: &Config,
    x0: &RateState,
    inputs: &[(f64, Axes<f64>)],
    mut on_sample: impl FnMut(f64, &RateState),
) -> Result<(), SimError> {
    cfg.validate()?;
    let model = cfg.model()?;
    let mut plant = Plant::new(
        model,
        x0,
        cfg.faults,
        cfg.loop_.dt() / f64::from(cfg.loop_.plant_substeps),
    );
    for (i, (t, duty)) in inputs.iter().enumerate() {
        on_sample(*t, &plant.state());
        if let Some((t_next, _)) = inputs.get(i + 1) {
            plant.advance(*duty, t_next - t);
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scenario::ScenarioName;

    #[test]
    fn same_inputs_same_trajectory() {
        let cfg = Config::default();
        let sc = Scenario::new(ScenarioName::Square, &cfg.model().unwrap());
        let mut a = Vec::new();
        let mut b = Vec::new();
        run_closed_loop(&cfg, &sc, LawKind::SmdoSmc, 2.0, |r| a.push(*r)).unwrap();
        run_closed_loop(&cfg, &sc, LawKind::SmdoSmc, 2.0, |r| b.push(*r)).unwrap();
        assert_eq!(a.len(), 2001);
        // Bitwise equality (NaN rates included), without printing 2001 records on failure.
        assert!(
            format!("{a:?}") == format!("{b:?}"),
            "two runs of the same loop differ"
        );
    }

    #[test]
    fn command_is_applied_one_tick_later() {
        let cfg = Config::default();
        let sc = Scenario::new(ScenarioName::Sine, &cfg.model().unwrap());
        let mut recs = Vec::new();
        run_closed_loop(&cfg, &sc, LawKind::Pid, 0.1, |r| recs.push(*r)).unwrap();
        assert_eq!(recs[0].applied, Axes::splat(0.0));
        for w in recs.windows(2) {
            assert_eq!(w[1].applied, w[0].command.duty);
        }
    }
}
