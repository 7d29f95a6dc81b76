//! Step 3 of the paper (eq. 32-38): from a desired thrust `delta1` to rotor duty through the
//! first-order rotor lags, shared by the SMDO-SMC and the classical SMC baseline.
//!
//! `z = delta1 - rho1(x3)`, `u = g2^-1 (-f2 + J1^-1 (delta1' + w g1^T s + K3 z))`, with
//! `delta1'` from a first-order Levant differentiator (the paper), then limited and clamped. A
//! discontinuous `delta1` (a sign function in it) makes `delta1'` spike, which is exactly the
//! chattering the SMDO removes.
//!
//! With a plan, `delta1` is the planned thrust `rho1(x3_plan)` plus a correction, and only the
//! correction is differentiated: the plan's thrust rate is known exactly, so on the plan the
//! law returns the planned duty. The correction's derivative comes from the Levant
//! differentiator or, optionally, from a linear filter `w^2 s / (s + w)^2` (no sample-rate
//! switching: the Levant differentiator's own chatter, about `1.1 L T / J1` of duty per
//! second, is then gone).

use super::{ActuatorLimits, ThrustMap};
use crate::axes::Axes;
use crate::levant::Levant1;
use crate::lti::{second_order_lowpass, DiscreteLti, LtiError};
use crate::model::Point;
use crate::observer::Estimate;
use nalgebra::SVector;
use serde::{Deserialize, Serialize};

/// How `delta1'` (or, with a plan, its correction's derivative) is estimated.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum Delta1Derivative {
    /// First-order Levant differentiator (paper eq. 57), Lipschitz constant `delta1_lipschitz`.
    #[default]
    Levant,
    /// Critically damped linear filter of bandwidth `delta1_filter_rad_s`.
    Linear,
}

/// The estimator of one law, per axis.
#[derive(Debug, Clone)]
enum Slope {
    Levant(Axes<Levant1>),
    Linear {
        filter: Axes<DiscreteLti<2>>,
        state: Axes<SVector<f64, 2>>,
    },
}

impl Slope {
    fn reset(&mut self, f: Axes<f64>) {
        match self {
            Slope::Levant(d) => {
                d.h.reset(f.h, 0.0);
                d.v.reset(f.v, 0.0);
            }
            Slope::Linear { state, .. } => *state = f.map(|x| SVector::from([x, 0.0])),
        }
    }

    #[inline]
    fn step(&mut self, f: Axes<f64>) -> Axes<f64> {
        match self {
            Slope::Levant(d) => Axes::new(d.h.step(f.h), d.v.step(f.v)),
            Slope::Linear { filter, state } => {
                filter.h.step(&mut state.h, f.h);
                filter.v.step(&mut state.v, f.v);
                Axes::new(state.h[1], state.v[1])
            }
        }
    }
}

/// The backstepping's gains and its derivative estimator.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BacksteppingGains {
    pub k3: Axes<f64>,
    pub cross_weight: f64,
    pub derivative: Delta1Derivative,
    /// Bound on `|delta1''|` (N/s^2) for the Levant differentiator.
    pub delta1_lipschitz: Axes<f64>,
    /// Bandwidth of the linear derivative filter, rad/s.
    pub delta1_filter_rad_s: Axes<f64>,
}

#[derive(Debug, Clone)]
pub struct Backstepping {
    pub map: ThrustMap,
    k3: Axes<f64>,
    cross_weight: f64,
    slope: Slope,
}

impl Backstepping {
    pub fn new(map: ThrustMap, gains: BacksteppingGains, dt: f64) -> Result<Self, LtiError> {
        let slope = match gains.derivative {
            Delta1Derivative::Levant => {
                let d = |l: f64| Levant1::new(l, dt);
                Slope::Levant(Axes::new(
                    d(gains.delta1_lipschitz.h),
                    d(gains.delta1_lipschitz.v),
                ))
            }
            Delta1Derivative::Linear => {
                let f = |w: f64| {
                    let (a, b) = second_order_lowpass(w);
                    DiscreteLti::zoh(a, b, dt)
                };
                Slope::Linear {
                    filter: Axes::new(
                        f(gains.delta1_filter_rad_s.h)?,
                        f(gains.delta1_filter_rad_s.v)?,
                    ),
                    state: Axes::splat(SVector::zeros()),
                }
            }
        };
        Ok(Self {
            map,
            k3: gains.k3,
            cross_weight: gains.cross_weight,
            slope,
        })
    }

    /// Starts the derivative estimator at `delta1` (less the planned thrust, with a plan) with
    /// zero slope (bumpless).
    pub fn reset(&mut self, delta1: Axes<f64>, planned_thrust: Option<Axes<f64>>) {
        self.slope
            .reset(delta1 - planned_thrust.unwrap_or(Axes::splat(0.0)));
    }

    /// `g1` with `cos(pitch)` bounded below, so its inverse never divides by zero.
    #[inline]
    pub fn guarded_g1(&self, pitch: f64) -> Axes<f64> {
        self.guarded_g1_of(pitch.cos(), self.map.model.j_h(pitch))
    }

    /// [`Backstepping::guarded_g1`] from `cos(pitch)` and `J_h(pitch)` (a plan has them).
    #[inline]
    pub fn guarded_g1_of(&self, cos_pitch: f64, j_h: f64) -> Axes<f64> {
        let m = &self.map.model;
        let c = cos_pitch.max(self.map.limits.cos_pitch_min);
        Axes::new(m.p.l_t * c / j_h, m.p.l_m / m.j_v)
    }

    pub fn limits(&self) -> &ActuatorLimits {
        &self.map.limits
    }

    /// Duty for desired thrust `delta1`; `surface` is the outer loop's sliding variable
    /// (the `g1^T sigma` cross term); `planned` the plan's thrust and thrust rate, if any.
    #[inline]
    pub fn step(
        &mut self,
        est: &Estimate,
        delta1: Axes<f64>,
        surface: Axes<f64>,
        planned: Option<(Axes<f64>, Axes<f64>)>,
    ) -> Axes<f64> {
        let pt = self.map.model.point(est.angle.v, est.rotor);
        self.step_at(est, &pt, delta1, surface, planned)
    }

    /// [`Backstepping::step`] given the model's point at the estimate's pitch and rotors
    /// (which the law shares).
    #[inline]
    pub(crate) fn step_at(
        &mut self,
        est: &Estimate,
        pt: &Point,
        delta1: Axes<f64>,
        surface: Axes<f64>,
        planned: Option<(Axes<f64>, Axes<f64>)>,
    ) -> Axes<f64> {
        let delta1_dot = match planned {
            Some((thrust, thrust_rate)) => thrust_rate + self.slope.step(delta1 - thrust),
            None => self.slope.step(delta1),
        };
        let m = &self.map.model;
        let rho1 = m.thrust_at(pt);
        let j1 = self.map.guarded_slope_at(est.rotor, pt);
        let g1 = self.guarded_g1_of(pt.cos_pitch(), pt.j_h());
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
