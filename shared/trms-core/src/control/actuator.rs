//! Actuator limits and the static thrust map seen from the controller.
//!
//! The fitted rotor polynomials are only trustworthy, and only invertible, on part of
//! [-1, 1]: the tail thrust is flat and even decreasing for duty in about [0.71, 0.91] and
//! [-0.88, -0.66]. The controllers therefore restrict themselves to a range where each map is
//! monotone (configurable), and bound the slope `J1` they divide by from below.

use crate::axes::Axes;
use crate::model::Model;
use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ActuatorLimits {
    /// Lowest duty a controller commands, per axis.
    pub duty_min: Axes<f64>,
    /// Highest duty a controller commands, per axis.
    pub duty_max: Axes<f64>,
    /// Lower bound on `|J1| = |dF/du|` (N per unit duty) used in the backstepping inversion.
    pub j1_min: f64,
    /// Lower bound on `cos(pitch)` used when inverting `g1` (the yaw gain vanishes at +-pi/2).
    pub cos_pitch_min: f64,
}

impl Default for ActuatorLimits {
    fn default() -> Self {
        Self {
            duty_min: Axes::new(-0.65, -1.0),
            duty_max: Axes::new(0.70, 1.0),
            j1_min: 0.05,
            cos_pitch_min: 0.2,
        }
    }
}

impl ActuatorLimits {
    #[inline]
    pub fn clamp(&self, duty: Axes<f64>) -> Axes<f64> {
        Axes::new(
            duty.h.clamp(self.duty_min.h, self.duty_max.h),
            duty.v.clamp(self.duty_min.v, self.duty_max.v),
        )
    }
}

/// Thrust map restricted to the limits: forward, slope and inverse.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ThrustMap {
    pub model: Model,
    pub limits: ActuatorLimits,
    /// Thrust at `duty_min` and `duty_max`, N.
    pub thrust_min: Axes<f64>,
    pub thrust_max: Axes<f64>,
}

impl ThrustMap {
    pub fn new(model: Model, limits: ActuatorLimits) -> Self {
        Self {
            thrust_min: model.thrust(limits.duty_min),
            thrust_max: model.thrust(limits.duty_max),
            model,
            limits,
        }
    }

    /// Clips a desired thrust to what the limited actuator can produce.
    #[inline]
    pub fn clip_thrust(&self, f: Axes<f64>) -> Axes<f64> {
        Axes::new(
            f.h.clamp(self.thrust_min.h, self.thrust_max.h),
            f.v.clamp(self.thrust_min.v, self.thrust_max.v),
        )
    }

    /// `J1` at `rotor`, evaluated inside the limits and bounded below by `j1_min`.
    #[inline]
    pub fn guarded_slope(&self, rotor: Axes<f64>) -> Axes<f64> {
        self.model
            .thrust_slope(self.limits.clamp(rotor))
            .map(|j| j.max(self.limits.j1_min))
    }

    /// Duty giving thrust `f` in steady state (bisection on the monotone range; 40 fixed
    /// iterations, so its cost is constant and it never allocates).
    #[inline]
    pub fn inverse(&self, f: Axes<f64>) -> Axes<f64> {
        let f = self.clip_thrust(f);
        let solve = |target: f64,
                     lo: f64,
                     hi: f64,
                     pick: fn(Axes<f64>) -> f64,
                     mk: fn(f64) -> Axes<f64>| {
            let (mut a, mut b) = (lo, hi);
            for _ in 0..40 {
                let m = 0.5 * (a + b);
                if pick(self.model.thrust(mk(m))) < target {
                    a = m;
                } else {
                    b = m;
                }
            }
            0.5 * (a + b)
        };
        Axes::new(
            solve(
                f.h,
                self.limits.duty_min.h,
                self.limits.duty_max.h,
                |a| a.h,
                |u| Axes::new(u, 0.0),
            ),
            solve(
                f.v,
                self.limits.duty_min.v,
                self.limits.duty_max.v,
                |a| a.v,
                |u| Axes::new(0.0, u),
            ),
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn default_ranges_are_monotone_and_inverse_roundtrips() {
        let map = ThrustMap::new(Model::default(), ActuatorLimits::default());
        let lim = map.limits;
        let n = 2000;
        let mut prev = map.model.thrust(lim.duty_min);
        for i in 1..=n {
            let u = lim.duty_min + (lim.duty_max - lim.duty_min) * (i as f64 / n as f64);
            let f = map.model.thrust(u);
            assert!(f.h > prev.h && f.v > prev.v, "not monotone at {u:?}");
            prev = f;
        }
        for u in [-0.6, -0.2, 0.0, 0.3, 0.65] {
            let d = map.inverse(map.model.thrust(Axes::new(u, u)));
            assert!((d.h - u).abs() < 1e-9 && (d.v - u).abs() < 1e-9, "{d:?}");
        }
        assert!(map.guarded_slope(Axes::splat(0.95)).h >= lim.j1_min);
    }
}
