//! Step 3 of the paper (eq. 32-38): from a desired thrust `delta1` to rotor duty through the
//! first-order rotor lags, shared by the SMDO-SMC and the classical SMC baseline.
//!
//! `z = delta1 - rho1(x3)`, `u = g2^-1 (-f2 + J1^-1 (delta1' + w g1^T s + K3 z))`, with
//! `delta1'` from a first-order Levant differentiator, then limited and clamped. A
//! discontinuous `delta1` (a sign function in it) makes `delta1'` spike, which is exactly the
//! chattering the SMDO removes.

use super::{ActuatorLimits, ThrustMap};
use crate::axes::Axes;
use crate::levant::Levant1;
use crate::observer::Estimate;

#[derive(Debug, Clone)]
pub struct Backstepping {
    pub map: ThrustMap,
    k3: Axes<f64>,
    cross_weight: f64,
    delta1_diff: Axes<Levant1>,
}

impl Backstepping {
    /// `delta1_lipschitz` bounds `|delta1''|` (N/s^2) for its differentiator.
    pub fn new(
        map: ThrustMap,
        k3: Axes<f64>,
        delta1_lipschitz: Axes<f64>,
        cross_weight: f64,
        dt: f64,
    ) -> Self {
        let d = |l: f64| Levant1::new(l, dt);
        Self {
            map,
            k3,
            cross_weight,
            delta1_diff: Axes::new(d(delta1_lipschitz.h), d(delta1_lipschitz.v)),
        }
    }

    /// Starts the differentiator at `delta1` with zero slope (bumpless).
    pub fn reset(&mut self, delta1: Axes<f64>) {
        self.delta1_diff.h.reset(delta1.h, 0.0);
        self.delta1_diff.v.reset(delta1.v, 0.0);
    }

    /// `g1` with `cos(pitch)` bounded below, so its inverse never divides by zero.
    #[inline]
    pub fn guarded_g1(&self, pitch: f64) -> Axes<f64> {
        let m = &self.map.model;
        let c = pitch.cos().max(self.map.limits.cos_pitch_min);
        Axes::new(m.p.l_t * c / m.j_h(pitch), m.p.l_m / m.j_v)
    }

    pub fn limits(&self) -> &ActuatorLimits {
        &self.map.limits
    }

    /// Duty for desired thrust `delta1`; `surface` is the outer loop's sliding variable
    /// (the `g1^T sigma` cross term).
    #[inline]
    pub fn step(&mut self, est: &Estimate, delta1: Axes<f64>, surface: Axes<f64>) -> Axes<f64> {
        let delta1_dot = Axes::new(
            self.delta1_diff.h.step(delta1.h),
            self.delta1_diff.v.step(delta1.v),
        );
        let m = &self.map.model;
        let rho1 = m.thrust(est.rotor);
        let j1 = self.map.guarded_slope(est.rotor);
        let g1 = self.guarded_g1(est.angle.v);
        let z = delta1 - rho1;
        // g2 = 1/T and f2 = -x3/T, so g2^-1 (-f2 + w) = x3 + T w.
        let u = est.rotor
            + m.rotor_time_constant()
                * (delta1_dot + g1 * surface * self.cross_weight + self.k3 * z)
                / j1;
        let lim = &self.map.limits;
        let u = u.zip(est.rotor - lim.max_duty_below_rotor, f64::max);
        lim.clamp(u.map(|x| if x.is_finite() { x } else { 0.0 }))
    }
}
