//! Actuator limits and the static thrust map seen from the controller.
//!
//! The fitted rotor polynomials are only trustworthy, and only invertible, on part of
//! [-1, 1]: the tail thrust is flat and even decreasing for duty in about [0.71, 0.91] and
//! [-0.88, -0.66]. The controllers therefore restrict themselves to a range where each map is
//! monotone (configurable), and bound the slope `J1` they divide by from below.

use crate::axes::Axes;
use crate::model::{Model, Point};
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
    /// How far below the rotor's own filtered state `x3` the SMDO-SMC may command, per axis
    /// (2 = no limit). Spinning a rotor down is fast and spinning it back up slow (the main
    /// rotor gains at most ~0.05 N/s near hover), so a deep dip costs seconds of thrust.
    pub max_duty_below_rotor: Axes<f64>,
}

impl Default for ActuatorLimits {
    fn default() -> Self {
        Self {
            duty_min: Axes::new(-0.65, -1.0),
            duty_max: Axes::new(0.70, 1.0),
            j1_min: 0.0315,
            cos_pitch_min: 0.2,
            max_duty_below_rotor: Axes::new(2.0, 2.23),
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
    /// Thrust sampled at `TABLE` equal duty steps over each axis's range, for the inverse's
    /// first guess.
    table: Axes<[f64; TABLE]>,
}

const TABLE: usize = 65;

impl ThrustMap {
    pub fn new(model: Model, limits: ActuatorLimits) -> Self {
        let sample = |g: &dyn Fn(f64) -> f64, lo: f64, hi: f64| {
            std::array::from_fn(|i| g(lo + (hi - lo) * i as f64 / (TABLE - 1) as f64))
        };
        Self {
            thrust_min: model.thrust(limits.duty_min),
            thrust_max: model.thrust(limits.duty_max),
            table: Axes::new(
                sample(&|u| model.thrust_h(u), limits.duty_min.h, limits.duty_max.h),
                sample(&|u| model.thrust_v(u), limits.duty_min.v, limits.duty_max.v),
            ),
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

    /// [`ThrustMap::guarded_slope`] given the model's point at `rotor`: the point's slope
    /// where the rotors are inside the limits already (the clamp changes nothing, so neither
    /// does using it), evaluated afresh where they are not.
    #[inline]
    pub(crate) fn guarded_slope_at(&self, rotor: Axes<f64>, pt: &Point) -> Axes<f64> {
        let inside = self.limits.clamp(rotor);
        let slope = if inside == rotor {
            self.model.thrust_slope_at(pt)
        } else {
            self.model.thrust_slope(inside)
        };
        slope.map(|j| j.max(self.limits.j1_min))
    }

    /// The main duty that holds the beam still at `pitch` (tail off: its thrust would turn
    /// the beam), clipped to the limits: where a plan or a gravity feed-forward settles.
    #[inline]
    pub fn hover_duty(&self, pitch: f64) -> f64 {
        self.inverse(Axes::new(0.0, self.model.hover_thrust(pitch)))
            .v
    }

    /// Whether [`ThrustMap::hover_duty`] holds `pitch` within the limits (not only clipped
    /// towards it); `false` if the thrust is not finite.
    pub fn holds(&self, pitch: f64) -> bool {
        (self.thrust_min.v..=self.thrust_max.v).contains(&self.model.hover_thrust(pitch))
    }

    /// Duty giving thrust `f` in steady state. A table look-up brackets the solution in one
    /// of 64 monotone segments; Newton steps kept inside the segment refine it. Fixed work, no
    /// allocation.
    #[inline]
    pub fn inverse(&self, f: Axes<f64>) -> Axes<f64> {
        let f = self.clip_thrust(f);
        let m = &self.model;
        let lim = &self.limits;
        let slope_h = |u: f64| m.thrust_slope(Axes::new(u, 0.0)).h;
        let slope_v = |u: f64| m.thrust_slope(Axes::new(0.0, u)).v;
        Axes::new(
            invert(
                &self.table.h,
                |u| m.thrust_h(u),
                slope_h,
                f.h,
                lim.duty_min.h,
                lim.duty_max.h,
            ),
            invert(
                &self.table.v,
                |u| m.thrust_v(u),
                slope_v,
                f.v,
                lim.duty_min.v,
                lim.duty_max.v,
            ),
        )
    }
}

/// Solves `g(u) = target` for increasing `g` tabulated at `TABLE` points on `[lo, hi]`.
#[inline]
fn invert(
    table: &[f64; TABLE],
    g: impl Fn(f64) -> f64,
    dg: impl Fn(f64) -> f64,
    target: f64,
    lo: f64,
    hi: f64,
) -> f64 {
    let i = table.partition_point(|&y| y < target).clamp(1, TABLE - 1);
    let step = (hi - lo) / (TABLE - 1) as f64;
    let (a, b) = (lo + step * (i - 1) as f64, lo + step * i as f64);
    let (ya, yb) = (table[i - 1], table[i]);
    let mut u = if yb > ya {
        a + (target - ya) / (yb - ya) * step
    } else {
        a
    };
    for _ in 0..3 {
        let d = dg(u);
        if d <= 0.0 {
            break;
        }
        u = (u - (g(u) - target) / d).clamp(a, b);
    }
    u
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The slope from a shared point is the slope evaluated afresh, bit for bit, with the
    /// rotors inside the duty limits, outside them (where the clamp matters) and beyond the
    /// polynomials' range.
    #[test]
    fn the_guarded_slope_from_a_point_is_the_guarded_slope() {
        let map = ThrustMap::new(Model::default(), ActuatorLimits::default());
        for rotor in [
            Axes::new(0.1, 0.8),
            Axes::new(-0.9, 0.99),
            Axes::new(0.0, -0.0),
            Axes::new(1.4, -1.3),
        ] {
            let pt = map.model.point(0.3, rotor);
            let (a, b) = (map.guarded_slope_at(rotor, &pt), map.guarded_slope(rotor));
            assert_eq!(
                (a.h.to_bits(), a.v.to_bits()),
                (b.h.to_bits(), b.v.to_bits())
            );
        }
    }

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
            assert!((d.h - u).abs() < 1e-8 && (d.v - u).abs() < 1e-8, "{d:?}");
        }
        assert!(map.guarded_slope(Axes::splat(0.95)).h >= lim.j1_min);
    }
}
