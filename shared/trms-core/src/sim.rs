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

use crate::axes::Axes;
use crate::config::{Config, ConfigError};
use crate::control::{Command, ControlLaw, Controller, LawKind, Pid, Smc, SmdoSmc};
use crate::indices::{IndexAccumulator, Indices};
use crate::lti::LtiError;
use crate::model::RateState;
use crate::observer::{Estimate, Observer};
use crate::plant::{Measurement, Plant, Sensor};
use crate::reference::{RefSample, ReferenceGenerator};
use crate::scenario::Scenario;
use thiserror::Error;

#[derive(Debug, Error)]
pub enum SimError {
    #[error(transparent)]
    Config(#[from] ConfigError),
    #[error("filter design: {0}")]
    Lti(#[from] LtiError),
    #[error("duration must be positive and finite, got {0}")]
    Duration(f64),
}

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

/// Builds the observer and the controller of a run from the configuration: the one place
/// where configuration becomes step functions, shared with the services.
pub fn build_loop(
    cfg: &Config,
    scenario: &Scenario,
    law: LawKind,
) -> Result<(Observer, Controller), SimError> {
    cfg.validate()?;
    let model = cfg.model()?;
    let dt = cfg.loop_.dt();
    let observer = Observer::new(model, cfg.observer, dt)?;
    let reference =
        ReferenceGenerator::new(scenario.shape, cfg.reference.prefilter_omega_rad_s, dt)?;
    let law = match law {
        LawKind::SmdoSmc => {
            ControlLaw::SmdoSmc(SmdoSmc::new(model, cfg.actuator, cfg.smdo_smc, dt))
        }
        LawKind::Pid => ControlLaw::Pid(Pid::new(model, cfg.actuator, cfg.pid, dt)),
        LawKind::Smc => ControlLaw::Smc(Smc::new(model, cfg.actuator, cfg.smc)),
    };
    Ok((observer, Controller::new(reference, law)))
}

/// The summary of one closed-loop run.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RunSummary {
    pub cycles: u64,
    pub indices: Indices,
    /// Whether any state became non-finite (the run then stops early).
    pub diverged: bool,
}

/// Runs ticks `0..=duration/dt` (so a 50 s run includes t = 50 s, as the paper's indices do).
pub fn run_closed_loop(
    cfg: &Config,
    scenario: &Scenario,
    law: LawKind,
    duration_s: f64,
    mut on_tick: impl FnMut(&TickRecord),
) -> Result<RunSummary, SimError> {
    if !(duration_s.is_finite() && duration_s > 0.0) {
        return Err(SimError::Duration(duration_s));
    }
    let (mut observer, mut controller) = build_loop(cfg, scenario, law)?;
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
    let mut prev: Option<Command> = None;
    let mut diverged = false;
    let mut cycles = 0;
    for k in 0..=last {
        let applied = prev.map_or(Axes::splat(0.0), |c| c.duty);
        let truth = plant.state();
        let measurement = sensor.measure(&truth, applied);
        let estimate = observer.step(&measurement, prev.map(|c| c.delta1));
        let (reference, command) = controller.step(k, &estimate);
        acc.push(k, reference.raw, truth.angle, applied);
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
    })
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
