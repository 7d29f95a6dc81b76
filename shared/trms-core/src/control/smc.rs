//! Classical first-order sliding mode control, the baseline whose chattering the paper
//! removes: sliding variable `s = e' + lambda e`, desired thrust
//! `delta1 = g1^-1 (x1d'' + lambda e' - f1 + K sgn(s))` with the switching term in it, and
//! the same backstepping through the rotor lags as the SMDO-SMC. The sign function makes
//! `delta1` discontinuous; differentiating it for the backstepping turns every switch into a
//! spike in the duty. That is the chattering the SMDO-SMC avoids by rejecting disturbances
//! with a filtered estimate instead of a switching term.

use super::backstepping::{Backstepping, BacksteppingGains, Delta1Derivative};
use super::{ActuatorLimits, Command, ThrustMap};
use crate::axes::Axes;
use crate::levant::sgn;
use crate::model::Model;
use crate::observer::Estimate;
use crate::reference::RefSample;
use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SmcConfig {
    /// Sliding surface slope, 1/s.
    pub lambda: Axes<f64>,
    /// Switching gain, rad/s^2.
    pub k: Axes<f64>,
    /// Backstepping gain (as `smdo_smc.k3`), 1/s.
    pub k3: Axes<f64>,
    /// Lipschitz constant of the delta1 differentiator, N/s^2.
    pub delta1_lipschitz: Axes<f64>,
}

impl Default for SmcConfig {
    fn default() -> Self {
        Self {
            lambda: Axes::new(1.01, 2.18),
            k: Axes::new(0.332, 0.687),
            k3: Axes::new(9.82, 1.45),
            delta1_lipschitz: Axes::new(0.493, 0.209),
        }
    }
}

#[derive(Debug, Clone)]
pub struct Smc {
    cfg: SmcConfig,
    model: Model,
    back: Backstepping,
}

impl Smc {
    pub fn new(model: Model, limits: ActuatorLimits, cfg: SmcConfig, dt: f64) -> Self {
        let map = ThrustMap::new(model, limits);
        let gains = BacksteppingGains {
            k3: cfg.k3,
            cross_weight: 0.0,
            derivative: Delta1Derivative::Levant,
            delta1_lipschitz: cfg.delta1_lipschitz,
            delta1_filter_rad_s: Axes::splat(1.0),
        };
        Self {
            back: Backstepping::new(map, gains, dt)
                .expect("the Levant differentiator has no filter to design"),
            cfg,
            model,
        }
    }

    fn virtual_control(&self, est: &Estimate, r: &RefSample) -> (Axes<f64>, Axes<f64>) {
        let e = r.pos - est.angle;
        let ed = r.vel - est.rate;
        let s = ed + self.cfg.lambda * e;
        let f1 = self.model.f1(est.angle, est.rate, est.rotor) + est.reaction;
        let g1 = self.back.guarded_g1(est.angle.v);
        let delta1 = (r.acc + self.cfg.lambda * ed - f1 + self.cfg.k * s.map(sgn)) / g1;
        (self.back.map.clip_thrust(delta1), s)
    }

    pub fn reset(&mut self, est: &Estimate, r: &RefSample) {
        let (delta1, _) = self.virtual_control(est, r);
        self.back.reset(delta1, None);
    }

    #[inline]
    pub fn step(&mut self, est: &Estimate, r: &RefSample) -> Command {
        let (delta1, s) = self.virtual_control(est, r);
        let duty = self.back.step(est, delta1, s, None);
        Command {
            duty,
            delta1,
            surface: s,
        }
    }
}
