//! Control laws, all on the same interface: the observer's [`Estimate`] and the tick's
//! [`RefSample`] in, a [`Command`] out.
//!
//! - [`smdo_smc`]: the paper's SMDO-SMC with backstepping (sections 3-4).
//! - [`pid`]: decoupled PID baseline.
//! - [`smc`]: classical first-order SMC with a sign function, to show the chattering the
//!   paper removes.
//! - [`backstepping`]: the paper's step 3, shared by both sliding mode laws.
//!
//! [`Controller`] pairs a law with the reference generator, which is what the controller
//! service runs each tick. Dispatch is an enum: no allocation, no virtual call.

pub mod actuator;
pub mod backstepping;
pub mod pid;
pub mod smc;
pub mod smdo_smc;

use crate::adapt::{GainInputs, ThrustGain};
use crate::axes::Axes;
use crate::model::{Model, Point, RateState};
use crate::observer::Estimate;
use crate::plan::{PlanSample, Planner};
use crate::reference::{RefSample, ReferenceGenerator};
use serde::{Deserialize, Serialize};

pub use actuator::{ActuatorLimits, ThrustMap};
pub use pid::{Pid, PidConfig};
pub use smc::{Smc, SmcConfig};
pub use smdo_smc::{SmdoSmc, SmdoSmcConfig};

/// What a controller asks of the plant for the next tick.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Command {
    /// Rotor duty, clamped to the actuator limits.
    pub duty: Axes<f64>,
    /// The virtual control (desired thrust), N; the SMDO of the next tick integrates it.
    /// Laws without one report the thrust their duty asks for.
    pub delta1: Axes<f64>,
    /// The law's sliding variable (sigma for SMDO-SMC, s for SMC, the error for PID).
    pub surface: Axes<f64>,
}

/// Which law.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[cfg_attr(feature = "cli", derive(clap::ValueEnum))]
#[serde(rename_all = "kebab-case")]
pub enum LawKind {
    #[default]
    SmdoSmc,
    Pid,
    Smc,
}

impl LawKind {
    pub const ALL: [LawKind; 3] = [LawKind::SmdoSmc, LawKind::Pid, LawKind::Smc];
    pub fn name(&self) -> &'static str {
        match self {
            LawKind::SmdoSmc => "smdo-smc",
            LawKind::Pid => "pid",
            LawKind::Smc => "smc",
        }
    }
}

impl std::str::FromStr for LawKind {
    type Err = crate::UnknownName;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        LawKind::ALL
            .into_iter()
            .find(|l| l.name() == s)
            .ok_or_else(|| crate::UnknownName::new("controller", s, LawKind::ALL.map(|l| l.name())))
    }
}

#[derive(Debug, Clone)]
pub enum ControlLaw {
    SmdoSmc(SmdoSmc),
    Pid(Pid),
    Smc(Smc),
}

impl ControlLaw {
    /// Bumpless (re)start from the current estimate; `plan` is the tick's plan, if any.
    pub fn reset(&mut self, est: &Estimate, r: &RefSample, plan: Option<&PlanSample>) {
        match self {
            ControlLaw::SmdoSmc(c) => c.reset(est, r, plan),
            ControlLaw::Pid(c) => c.reset(est, r),
            ControlLaw::Smc(c) => c.reset(est, r),
        }
    }
    /// One tick; only the SMDO-SMC uses a plan's feed-forward.
    #[inline]
    pub fn step(&mut self, est: &Estimate, r: &RefSample, plan: Option<&PlanSample>) -> Command {
        self.step_at(est, r, plan, None)
    }

    /// [`ControlLaw::step`] given the model's point at the estimate, if the caller has it.
    #[inline]
    fn step_at(
        &mut self,
        est: &Estimate,
        r: &RefSample,
        plan: Option<&PlanSample>,
        at_est: Option<&Point>,
    ) -> Command {
        match (self, at_est) {
            (ControlLaw::SmdoSmc(c), Some(pt)) => c.step_at(est, r, plan, pt),
            (ControlLaw::SmdoSmc(c), None) => c.step(est, r, plan),
            (ControlLaw::Pid(c), _) => c.step(est, r),
            (ControlLaw::Smc(c), _) => c.step(est, r),
        }
    }
}

/// A law with its reference (and, optionally, the plan that replaces the prefiltered
/// reference and feeds its duty forward): the whole controller of one tick.
#[derive(Debug)]
pub struct Controller {
    pub reference: ReferenceGenerator,
    pub law: ControlLaw,
    planner: Option<Planner>,
    /// The plan of the last tick (with a planner).
    last_plan: Option<PlanSample>,
    /// The thrust gain's estimate and the model it is measured against (with a planner).
    thrust_gain: Option<(ThrustGain, Model, Axes<f64>)>,
    started: bool,
}

impl Controller {
    pub fn new(reference: ReferenceGenerator, law: ControlLaw) -> Self {
        Self {
            reference,
            law,
            planner: None,
            last_plan: None,
            thrust_gain: None,
            started: false,
        }
    }

    /// The same controller tracking `planner`'s plan instead of the prefiltered reference.
    pub fn with_planner(mut self, planner: Planner) -> Self {
        self.planner = Some(planner);
        self
    }

    /// The same controller with the rotors' thrust gain estimated against `model` (the
    /// observer's and the law's) and given to the plan and the law ([`crate::adapt`]). Only
    /// a controller with a planner uses it: without one, this is the controller unchanged.
    pub fn with_thrust_gain(mut self, gain: ThrustGain, model: Model) -> Self {
        if let Some(p) = self.planner.take() {
            self.planner = Some(p.with_estimated_thrust_gain());
            self.thrust_gain = Some((gain, model, Axes::splat(0.0)));
        }
        self
    }

    /// The thrust gain's tick: the estimate as the plan and the law take it (the SMDO's
    /// disturbance less the share the gain explains) and the gain.
    #[inline]
    fn thrust_gain_step(&mut self, est: &Estimate) -> (Estimate, Axes<f64>, Option<Point>) {
        let Some((gain, model, duty)) = &mut self.thrust_gain else {
            return (*est, Axes::splat(1.0), None);
        };
        if !self.started {
            // As a fresh process: it has sent no command yet.
            *duty = Axes::splat(0.0);
        }
        let pt = model.point(est.angle.v, est.rotor);
        let x = RateState {
            angle: est.angle,
            rate: est.rate,
            rotor: est.rotor,
        };
        // The duty over the coming interval is the last command (the one-tick delay).
        let terms = model.acceleration_terms_at(&x, *duty, &pt);
        let inputs = GainInputs {
            rate: est.rate,
            model_accel: terms.f1 + terms.g1 * terms.thrust + terms.reaction,
            thrust_accel: terms.g1 * terms.thrust,
            shape: Axes::new(1.0, pt.cos_pitch()),
        };
        if !self.started {
            gain.reset(&inputs);
        }
        gain.step(&inputs);
        // The SMDO's estimate is of -d: what the gain explains is taken out with its sign.
        let residual = Estimate {
            disturbance: est.disturbance + gain.explained(),
            ..*est
        };
        (residual, gain.gain(), Some(pt))
    }

    /// Runs the planner's optimisation on a worker thread (see [`Planner::solve_on_worker`]):
    /// the same commands bit for bit, a cheaper tick. Without a planner, nothing to do.
    pub fn solve_plan_on_worker(&mut self) -> std::io::Result<()> {
        match &mut self.planner {
            Some(p) => p.solve_on_worker(),
            None => Ok(()),
        }
    }

    /// The part of the last step that may wait until its command is out: waking the planner's
    /// worker for the iteration the step handed it (a system call that would otherwise
    /// delay one command in a hundred by 5-25 us). Loops call it after publishing each
    /// command; one that does not only loses the overlap (the worker is woken when the loop
    /// next waits for it). Without a worker, nothing to do.
    #[inline]
    pub fn after_output(&mut self) {
        if let Some(p) = &mut self.planner {
            p.after_output();
        }
    }

    /// The rotors' thrust gain as estimated now (1 until it has settled), if this controller
    /// estimates it ([`Controller::with_thrust_gain`]).
    pub fn thrust_gain(&self) -> Option<Axes<f64>> {
        self.thrust_gain.as_ref().map(|(g, _, _)| g.gain())
    }

    pub fn has_planner(&self) -> bool {
        self.planner.is_some()
    }

    /// The plan of the last tick, if this controller plans: its duty is the feed-forward.
    pub fn last_plan(&self) -> Option<&PlanSample> {
        self.last_plan.as_ref()
    }

    /// Forgets all state: the next step initialises from its estimate (used after a restart
    /// or a gap in the estimates).
    pub fn restart(&mut self) {
        self.started = false;
    }

    /// Tick `k` with its estimate.
    #[inline]
    pub fn step(&mut self, k: u64, est: &Estimate) -> (RefSample, Command) {
        if !self.started {
            self.reference.reset(est.angle, k);
            if let Some(p) = &mut self.planner {
                let x = RateState {
                    angle: est.angle,
                    rate: est.rate,
                    rotor: est.rotor,
                };
                // The observer starts the rotor states at the duty applied now.
                p.reset(k, &x, est.rotor, self.reference.segment(k));
            }
        }
        let mut r = self.reference.sample(k);
        let mut law_reset = !self.started;
        let (est, thrust_scale, at_est) = &self.thrust_gain_step(est);
        let plan = match &mut self.planner {
            Some(p) => {
                let x = RateState {
                    angle: est.angle,
                    rate: est.rate,
                    rotor: est.rotor,
                };
                // A new plan from the rig's state: the law restarts bumpless on it.
                law_reset |= self.started && p.resync_if_left(k, &x);
                let reference = &self.reference;
                // The SMDO's estimate is of -d.
                let s = p.sample(
                    k,
                    |kk| reference.segment(kk),
                    -est.disturbance,
                    *thrust_scale,
                );
                r.pos = s.angle;
                r.vel = s.rate;
                r.acc = s.accel;
                Some(s)
            }
            None => None,
        };
        self.last_plan = plan;
        if law_reset {
            self.law.reset(est, &r, plan.as_ref());
            self.started = true;
        }
        let cmd = self.law.step_at(est, &r, plan.as_ref(), at_est.as_ref());
        if let Some((_, _, duty)) = &mut self.thrust_gain {
            *duty = cmd.duty;
        }
        (r, cmd)
    }
}

/// Direction of an active saturation per axis: +1 at the upper limit, -1 at the lower, 0 free.
/// Integrators freeze when the error would push further into it (conditional integration).
#[inline]
pub(crate) fn saturation(duty: Axes<f64>, limits: &ActuatorLimits) -> Axes<i8> {
    let s = |u: f64, lo: f64, hi: f64| {
        if u >= hi - 1e-9 {
            1
        } else if u <= lo + 1e-9 {
            -1
        } else {
            0
        }
    };
    Axes::new(
        s(duty.h, limits.duty_min.h, limits.duty_max.h),
        s(duty.v, limits.duty_min.v, limits.duty_max.v),
    )
}

/// Integrates `e` by one step unless that would deepen the saturation `sat`.
#[inline]
pub(crate) fn integrate_unless_saturated(
    int: Axes<f64>,
    e: Axes<f64>,
    sat: Axes<i8>,
    dt: f64,
) -> Axes<f64> {
    let one = |i: f64, e: f64, s: i8| {
        if (s > 0 && e > 0.0) || (s < 0 && e < 0.0) {
            i
        } else {
            i + e * dt
        }
    };
    Axes::new(one(int.h, e.h, sat.h), one(int.v, e.v, sat.v))
}
