//! Classical first-order sliding mode control, the baseline whose chattering the paper
//! removes: `s = e' + lambda e`, desired thrust
//! `delta1 = g1^-1 (x1d'' + lambda e' - f1 + K sgn(s))`, duty from the static inverse of the
//! thrust map (the rotor lag is ignored, as a first-order design must).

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
}

impl Default for SmcConfig {
    fn default() -> Self {
        Self {
            lambda: Axes::new(1.5, 2.0),
            k: Axes::new(2.0, 3.0),
        }
    }
}

#[derive(Debug, Clone)]
pub struct Smc {
    cfg: SmcConfig,
    model: Model,
    map: ThrustMap,
}

impl Smc {
    pub fn new(model: Model, limits: ActuatorLimits, cfg: SmcConfig) -> Self {
        Self {
            cfg,
            model,
            map: ThrustMap::new(model, limits),
        }
    }

    pub fn reset(&mut self, _est: &Estimate, _r: &RefSample) {}

    #[inline]
    pub fn step(&mut self, est: &Estimate, r: &RefSample) -> Command {
        let e = r.pos - est.angle;
        let ed = r.vel - est.rate;
        let s = ed + self.cfg.lambda * e;
        let f1 = self.model.f1(est.angle, est.rate, est.rotor) + est.reaction;
        let c = est.angle.v.cos().max(self.map.limits.cos_pitch_min);
        let g1 = Axes::new(
            self.model.p.l_t * c / self.model.j_h(est.angle.v),
            self.model.p.l_m / self.model.j_v,
        );
        let delta1 = (r.acc + self.cfg.lambda * ed - f1 + self.cfg.k * s.map(sgn)) / g1;
        let duty = self.map.limits.clamp(self.map.inverse(delta1));
        Command {
            duty,
            delta1: self.map.clip_thrust(delta1),
            surface: s,
        }
    }
}
