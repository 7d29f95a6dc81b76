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

use super::{integrate_unless_saturated, saturation, ActuatorLimits, Command, ThrustMap};
use crate::axes::Axes;
use crate::levant::Levant1;
use crate::model::Model;
use crate::observer::Estimate;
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
}

impl Default for SmdoSmcConfig {
    fn default() -> Self {
        Self {
            lambda: Axes::new(1.75, 1.05),
            k2: Axes::new(0.137, 0.168),
            k3: Axes::new(5.61, 7.17),
            delta1_lipschitz: Axes::new(0.493, 0.209),
            cross_weight: 0.167,
            clip_delta1: true,
        }
    }
}

#[derive(Debug, Clone)]
pub struct SmdoSmc {
    cfg: SmdoSmcConfig,
    model: Model,
    map: ThrustMap,
    dt: f64,
    int_e: Axes<f64>,
    /// `e'(0) + 2 Lambda e(0)`, subtracted so that sigma(0) = 0.
    sigma_offset: Axes<f64>,
    delta1_diff: Axes<Levant1>,
    last_duty: Axes<f64>,
}

impl SmdoSmc {
    pub fn new(model: Model, limits: ActuatorLimits, cfg: SmdoSmcConfig, dt: f64) -> Self {
        let d = |l: f64| Levant1::new(l, dt);
        Self {
            delta1_diff: Axes::new(d(cfg.delta1_lipschitz.h), d(cfg.delta1_lipschitz.v)),
            map: ThrustMap::new(model, limits),
            cfg,
            model,
            dt,
            int_e: Axes::splat(0.0),
            sigma_offset: Axes::splat(0.0),
            last_duty: Axes::splat(0.0),
        }
    }

    pub fn reset(&mut self, est: &Estimate, r: &RefSample) {
        let e = r.pos - est.angle;
        let ed = r.vel - est.rate;
        self.int_e = Axes::splat(0.0);
        self.sigma_offset = ed + self.cfg.lambda * e * 2.0;
        let delta1 = self.virtual_control(est, r, e, ed, Axes::splat(0.0));
        self.delta1_diff.h.reset(delta1.h, 0.0);
        self.delta1_diff.v.reset(delta1.v, 0.0);
        self.last_duty = est.rotor;
    }

    #[inline]
    fn virtual_control(
        &self,
        est: &Estimate,
        r: &RefSample,
        e: Axes<f64>,
        ed: Axes<f64>,
        sigma: Axes<f64>,
    ) -> Axes<f64> {
        let lam = self.cfg.lambda;
        let f1 = self.model.f1(est.angle, est.rate, est.rotor) + est.reaction;
        let g1 = self.guarded_g1(est.angle.v);
        let raw =
            (r.acc + lam * ed * 2.0 + lam * lam * e - f1 + est.disturbance + self.cfg.k2 * sigma)
                / g1;
        if self.cfg.clip_delta1 {
            self.map.clip_thrust(raw)
        } else {
            raw
        }
    }

    #[inline]
    fn guarded_g1(&self, pitch: f64) -> Axes<f64> {
        let c = pitch.cos().max(self.map.limits.cos_pitch_min);
        Axes::new(
            self.model.p.l_t * c / self.model.j_h(pitch),
            self.model.p.l_m / self.model.j_v,
        )
    }

    #[inline]
    pub fn step(&mut self, est: &Estimate, r: &RefSample) -> Command {
        let lam = self.cfg.lambda;
        let e = r.pos - est.angle;
        let ed = r.vel - est.rate;
        let sigma = ed + lam * e * 2.0 + lam * lam * self.int_e - self.sigma_offset;
        let delta1 = self.virtual_control(est, r, e, ed, sigma);
        let delta1_dot = Axes::new(
            self.delta1_diff.h.step(delta1.h),
            self.delta1_diff.v.step(delta1.v),
        );
        let rho1 = self.model.thrust(est.rotor);
        let j1 = self.map.guarded_slope(est.rotor);
        let g1 = self.guarded_g1(est.angle.v);
        let z = delta1 - rho1;
        let tc = self.model.rotor_time_constant();
        // u = g2^-1 (-f2 + J1^-1 (...)) with g2 = 1/T, f2 = -x3/T.
        let u = est.rotor
            + tc * (delta1_dot + g1 * sigma * self.cfg.cross_weight + self.cfg.k3 * z) / j1;
        let u = u.zip(est.rotor - self.map.limits.max_duty_below_rotor, f64::max);
        let duty = self
            .map
            .limits
            .clamp(u.map(|x| if x.is_finite() { x } else { 0.0 }));
        // The integral term for the next tick, frozen where the command is saturated.
        self.int_e =
            integrate_unless_saturated(self.int_e, e, saturation(duty, &self.map.limits), self.dt);
        self.last_duty = duty;
        Command {
            duty,
            delta1,
            surface: sigma,
        }
    }
}
