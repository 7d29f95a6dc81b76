//! The paper's SMDO-SMC (sections 4.1-4.3), in discrete time.
//!
//! 1. Integral sliding surface (eq. 14): `sigma = e' + 2 L e + L^2 int e - e'(0) - 2 L e(0)`.
//! 2. Virtual control (eq. 29): `delta1 = g1^-1 (x1d'' + 2 L e' + L^2 e - f1 + v_eq_hat + K2 sigma)`
//!    with `v_eq_hat` from the SMDO in the observer. Optionally clipped to the thrust the
//!    limited actuator can give, which stops the SMDO (fed with delta1) winding up.
//! 3. Backstepping (eq. 32-38): `z = delta1 - rho1(x3)`,
//!    `u = g2^-1 (-f2 + J1^-1 (delta1' + w g1^T sigma + K3 z))` with `delta1'` from a
//!    first-order Levant differentiator, then clamped.
//!
//! Decisions the paper leaves open, all configurable:
//! - `w` weighs the cross term `g1^T sigma`, whose units the paper leaves unstated; at 1 it
//!   drives a limit cycle through the rotor reaction couplings.
//! - The integral of `e` freezes while the command is saturated in the direction the error
//!   pushes (conditional integration: the anti-windup).
//! - `J1` is evaluated inside the monotone duty range and bounded below; `cos(pitch)` in
//!   `g1` is bounded below, so nothing divides by zero.
//! - With a plan, the fast part of the rotors' reaction rates, where they depart from the
//!   plan's, is kept out of the rate error (see [`SmdoSmcConfig::reaction_decoupling_s`]).

use super::backstepping::{Backstepping, BacksteppingGains, Delta1Derivative};
use super::{integrate_unless_saturated, saturation, ActuatorLimits, Command, ThrustMap};
use crate::axes::Axes;
use crate::lti::LtiError;
use crate::model::{Model, Point};
use crate::observer::Estimate;
use crate::plan::PlanSample;
use crate::reference::RefSample;
use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SmdoSmcConfig {
    /// `Lambda`, 1/s: the bandwidth of the nominal error dynamics `(s + Lambda)^2`.
    pub lambda: Axes<f64>,
    /// `K2`, 1/s: convergence rate of sigma.
    pub k2: Axes<f64>,
    /// `K3`, 1/s: convergence rate of the backstepping error z.
    pub k3: Axes<f64>,
    /// Lipschitz constant `L` (bound on `|delta1''|`, N/s^2) of the delta1 differentiator.
    pub delta1_lipschitz: Axes<f64>,
    /// Weight `w` of the cross term `g1^T sigma` in eq. 38 (1 = the paper's form).
    pub cross_weight: f64,
    /// Clip delta1 to the thrust range the limited actuator can produce.
    pub clip_delta1: bool,
    /// How `delta1'` is estimated (with a plan: the derivative of delta1's correction).
    pub delta1_derivative: Delta1Derivative,
    /// Bandwidth of the linear derivative filter, rad/s.
    pub delta1_filter_rad_s: Axes<f64>,
    /// Time constant of the high-pass through which the rotors' reaction rates, less the
    /// plan's, are taken out of the rate error, s (0 = off; only with a plan).
    ///
    /// Each rotor's spin moves the other axis at once (eq. 4: the main rotor's speed is in
    /// the yaw rate, the tail rotor's in the pitch rate). On a rig that rests level near zero
    /// main thrust, where the thrust map is flattest, the main duty swings wide for little
    /// thrust; the yaw rate jumps with the main rotor's speed, the tail answers, and the tail's
    /// speed kicks the pitch rate in turn: a bang-bang limit cycle through both reactions,
    /// which `trms robust` found on most truths the law lost (docs/control.md). Answering
    /// only the slow part of those kicks breaks the cycle; slow departures from the plan
    /// still count in full, and the angles they move are fed back as before. Tuned with the
    /// SMDO's pitch `K1` of 6 (`ObserverConfig::default`), and only helpful with it: under
    /// the paper's 2.73 the SMDO saturates on those truths and the decoupling alone is worse.
    pub reaction_decoupling_s: f64,
    /// The decoupling fades out as the larger angle error from the plan grows to this, rad:
    /// a beam the plan has lost is moving, and the law must fight all of it. Positive (a
    /// fade of zero would take the decoupling away at any error: `reaction_decoupling_s = 0`
    /// is the way to turn it off); a value far beyond the rig's range, e.g. 100, fades
    /// nothing.
    pub reaction_decoupling_fade_rad: f64,
}

impl Default for SmdoSmcConfig {
    /// The gains for tracking the plan (see docs/control.md for how they were chosen).
    fn default() -> Self {
        Self {
            // Pitch 0.6 (was 0.3, as yaw): where the truth's balance differs from the model's
            // (docs/control.md, "Model mismatch") the plan drifts off the rig between its
            // re-starts (at most one a second), and 0.3 rad/s of pitch feedback around it let
            // the beam swing out of bounds; 0.6 keeps 17 more of the 200 robust samples
            // bounded and none fewer, with the nominal tables, the chattering margins and
            // stabilize-loe still within their targets.
            lambda: Axes::new(0.3, 0.6),
            k3: Axes::splat(3.0),
            delta1_derivative: Delta1Derivative::Linear,
            delta1_filter_rad_s: Axes::splat(5.0),
            reaction_decoupling_s: 3.0,
            reaction_decoupling_fade_rad: 0.3,
            ..Self::paper()
        }
    }
}

impl SmdoSmcConfig {
    /// The paper's law as tuned without a plan (prefiltered reference, Levant differentiator
    /// for `delta1'`).
    pub fn paper() -> Self {
        Self {
            lambda: Axes::new(1.75, 1.05),
            k2: Axes::new(0.137, 0.168),
            k3: Axes::new(5.61, 7.17),
            delta1_lipschitz: Axes::new(0.493, 0.209),
            cross_weight: 0.167,
            clip_delta1: true,
            delta1_derivative: Delta1Derivative::Levant,
            delta1_filter_rad_s: Axes::splat(5.0),
            reaction_decoupling_s: 0.0,
            reaction_decoupling_fade_rad: 0.3,
        }
    }
}

#[derive(Debug, Clone)]
pub struct SmdoSmc {
    cfg: SmdoSmcConfig,
    model: Model,
    back: Backstepping,
    dt: f64,
    int_e: Axes<f64>,
    /// `e'(0) + 2 Lambda e(0)`, subtracted so that sigma(0) = 0.
    sigma_offset: Axes<f64>,
    /// The reaction rates' departure from the plan's, low-passed (the part still answered).
    reaction_slow: Axes<f64>,
}

impl SmdoSmc {
    pub fn new(
        model: Model,
        limits: ActuatorLimits,
        cfg: SmdoSmcConfig,
        dt: f64,
    ) -> Result<Self, LtiError> {
        let map = ThrustMap::new(model, limits);
        let gains = BacksteppingGains {
            k3: cfg.k3,
            cross_weight: cfg.cross_weight,
            derivative: cfg.delta1_derivative,
            delta1_lipschitz: cfg.delta1_lipschitz,
            delta1_filter_rad_s: cfg.delta1_filter_rad_s,
        };
        Ok(Self {
            back: Backstepping::new(map, gains, dt)?,
            cfg,
            model,
            dt,
            int_e: Axes::splat(0.0),
            sigma_offset: Axes::splat(0.0),
            reaction_slow: Axes::splat(0.0),
        })
    }

    pub fn reset(&mut self, est: &Estimate, r: &RefSample, plan: Option<&PlanSample>) {
        let e = r.pos - est.angle;
        let ed = r.vel - est.rate;
        let pt = self.model.point(est.angle.v, est.rotor);
        let departure = self.reaction_departure(&pt, plan);
        self.reaction_slow = if departure.is_finite() {
            departure
        } else {
            Axes::splat(0.0)
        };
        self.int_e = Axes::splat(0.0);
        self.sigma_offset = ed + self.cfg.lambda * e * 2.0;
        let delta1 = self.virtual_control(est, r, e, ed, Axes::splat(0.0), plan);
        self.back.reset(delta1, plan.map(|p| p.thrust));
    }

    /// Eq. 29. Without a plan, the model terms `f1`, `g1` are evaluated at the estimate (the
    /// paper's feedback linearisation). With one they are the plan's: its thrust is what its
    /// model needs there (rotor reactions and the disturbance it planned with included), and
    /// the feedback adds the error terms and what the SMDO estimates beyond the plan's
    /// disturbance, `delta1 = rho1_plan + g1_plan^-1 (2 L e' + L^2 e + K2 sigma + v_eq_hat
    /// + d_plan)`. Linearising at the estimate instead would cancel gravity's own restoring
    /// pull wherever the beam has been pushed off the plan (a lost share of thrust leaves it
    /// low, where less thrust holds it), and would feed the rate estimate's noise through `f1`.
    #[inline]
    fn virtual_control(
        &self,
        est: &Estimate,
        r: &RefSample,
        e: Axes<f64>,
        ed: Axes<f64>,
        sigma: Axes<f64>,
        plan: Option<&PlanSample>,
    ) -> Axes<f64> {
        let lam = self.cfg.lambda;
        let feedback = lam * ed * 2.0 + lam * lam * e + self.cfg.k2 * sigma + est.disturbance;
        let raw = match plan {
            Some(p) => {
                // The rig answers a thrust with the plan's estimated gain ([`crate::adapt`];
                // the disturbance estimate is then what the gain leaves unexplained). Without
                // the estimate the gain is exactly 1, and so is this the plain `g1`.
                let g1 = self.back.guarded_g1_of(p.cos_pitch, p.inertia.h);
                let gain = Axes::splat(1.0) + p.thrust_excess;
                p.thrust + (feedback + p.disturbance) / (g1 * gain)
            }
            None => {
                let f1 = self.model.f1(est.angle, est.rate, est.rotor) + est.reaction;
                (r.acc - f1 + feedback) / self.back.guarded_g1(est.angle.v)
            }
        };
        if self.cfg.clip_delta1 {
            self.back.map.clip_thrust(raw)
        } else {
            raw
        }
    }

    /// The rotors' reaction rates at the estimate less the plan's (zero without a plan).
    #[inline]
    fn reaction_departure(&self, at_est: &Point, plan: Option<&PlanSample>) -> Axes<f64> {
        match plan {
            Some(p) => self.model.reaction_rate_at(at_est) - p.reaction_rate,
            None => Axes::splat(0.0),
        }
    }

    /// The fast part of the reaction rates' departure from the plan, faded out by the angle
    /// error `e`: what the rate error leaves out ([`SmdoSmcConfig::reaction_decoupling_s`]).
    #[inline]
    fn reaction_kick(
        &mut self,
        at_est: &Point,
        plan: Option<&PlanSample>,
        e: Axes<f64>,
    ) -> Axes<f64> {
        let tau = self.cfg.reaction_decoupling_s;
        // A NaN is off too (`validate` rejects it; `new` does not check).
        if tau.is_nan() || tau <= 0.0 || plan.is_none() {
            return Axes::splat(0.0);
        }
        let departure = self.reaction_departure(at_est, plan);
        // An estimate gone bad must not poison the filter's state until the next reset.
        if !departure.is_finite() {
            return Axes::splat(0.0);
        }
        self.reaction_slow =
            self.reaction_slow + (departure - self.reaction_slow) * (self.dt / tau).min(1.0);
        let lost = e.h.abs().max(e.v.abs()) / self.cfg.reaction_decoupling_fade_rad;
        (departure - self.reaction_slow) * (1.0 - lost).clamp(0.0, 1.0)
    }

    /// One tick; with a plan, `r` is the plan's state and its thrust is fed forward.
    #[inline]
    pub fn step(&mut self, est: &Estimate, r: &RefSample, plan: Option<&PlanSample>) -> Command {
        // The model's terms at the estimate once, for the reactions and the backstepping.
        let at_est = self.model.point(est.angle.v, est.rotor);
        self.step_at(est, r, plan, &at_est)
    }

    /// [`SmdoSmc::step`] given the model's point at the estimate (which the controller's
    /// thrust-gain estimate computes as well).
    #[inline]
    pub(crate) fn step_at(
        &mut self,
        est: &Estimate,
        r: &RefSample,
        plan: Option<&PlanSample>,
        at_est: &Point,
    ) -> Command {
        let lam = self.cfg.lambda;
        let e = r.pos - est.angle;
        // The rate error less the reactions' fast kicks (their share of `est.rate`).
        let ed = r.vel - est.rate + self.reaction_kick(at_est, plan, e);
        let sigma = ed + lam * e * 2.0 + lam * lam * self.int_e - self.sigma_offset;
        let delta1 = self.virtual_control(est, r, e, ed, sigma, plan);
        let duty = self.back.step_at(
            est,
            at_est,
            delta1,
            sigma,
            plan.map(|p| (p.thrust, p.thrust_rate)),
        );
        // The integral term for the next tick, frozen where the command is saturated.
        self.int_e = integrate_unless_saturated(
            self.int_e,
            e,
            saturation(duty, self.back.limits()),
            self.dt,
        );
        Command {
            duty,
            delta1,
            surface: sigma,
        }
    }
}
