//! Decoupled PID baseline: one PID per axis on the angle error, a filtered derivative, a
//! gravity feed-forward on pitch (the steady main-rotor duty that holds the reference pitch),
//! and conditional integration as anti-windup.

use super::{integrate_unless_saturated, saturation, ActuatorLimits, Command, ThrustMap};
use crate::axes::Axes;
use crate::model::Model;
use crate::observer::Estimate;
use crate::reference::RefSample;
use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PidConfig {
    /// Proportional gain, duty per rad.
    pub kp: Axes<f64>,
    /// Integral gain, duty per rad s.
    pub ki: Axes<f64>,
    /// Derivative gain, duty s per rad.
    pub kd: Axes<f64>,
    /// Derivative filter bandwidth N, rad/s (D(s) = kd s / (1 + s/N)).
    pub derivative_filter_rad_s: Axes<f64>,
    /// Add the hover duty of the reference pitch to the pitch output.
    pub gravity_feedforward: bool,
}

impl Default for PidConfig {
    fn default() -> Self {
        Self {
            kp: Axes::new(0.5, 0.325),
            ki: Axes::new(0.003, 2.0),
            kd: Axes::new(1.0, 3.0),
            derivative_filter_rad_s: Axes::new(26.3, 25.2),
            gravity_feedforward: true,
        }
    }
}

#[derive(Debug, Clone)]
pub struct Pid {
    cfg: PidConfig,
    model: Model,
    map: ThrustMap,
    dt: f64,
    int_e: Axes<f64>,
    prev_e: Axes<f64>,
    deriv: Axes<f64>,
}

impl Pid {
    pub fn new(model: Model, limits: ActuatorLimits, cfg: PidConfig, dt: f64) -> Self {
        Self {
            cfg,
            model,
            map: ThrustMap::new(model, limits),
            dt,
            int_e: Axes::splat(0.0),
            prev_e: Axes::splat(0.0),
            deriv: Axes::splat(0.0),
        }
    }

    pub fn reset(&mut self, est: &Estimate, r: &RefSample) {
        self.int_e = Axes::splat(0.0);
        self.prev_e = r.pos - est.angle;
        self.deriv = Axes::splat(0.0);
    }

    #[inline]
    pub fn step(&mut self, est: &Estimate, r: &RefSample) -> Command {
        let e = r.pos - est.angle;
        // Backward-Euler discretisation of kd s / (1 + s/N) on the error.
        let n = self.cfg.derivative_filter_rad_s;
        self.deriv = (self.deriv + n * (e - self.prev_e)) / (n * self.dt + 1.0);
        self.prev_e = e;
        let mut u = self.cfg.kp * e + self.cfg.ki * self.int_e + self.cfg.kd * self.deriv;
        if self.cfg.gravity_feedforward {
            u.v += self.map.hover_duty(r.pos.v);
        }
        let duty = self
            .map
            .limits
            .clamp(u.map(|x| if x.is_finite() { x } else { 0.0 }));
        self.int_e =
            integrate_unless_saturated(self.int_e, e, saturation(duty, &self.map.limits), self.dt);
        Command {
            duty,
            delta1: self.model.thrust(duty),
            surface: e,
        }
    }
}
