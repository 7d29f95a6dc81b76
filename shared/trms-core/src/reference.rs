//! Reference signals `x1d` with the two derivatives the controller needs.
//!
//! The paper's square wave is not twice differentiable, so it (and any constant set-point
//! with an initial offset) passes through a critically damped third-order prefilter
//! `w^3/(s + w)^3`, discretised exactly; its three states are `x1d`, `x1d'`, `x1d''`. The
//! prefilter starts at the measured angles of the first tick, so the reference moves smoothly
//! from where the rig is. Sines are differentiated analytically. Indices are computed against
//! the raw signal, as the paper's figures show it.

use crate::axes::Axes;
use crate::lti::{third_order_prefilter, DiscreteLti, LtiError};
use nalgebra::SVector;

/// The raw reference.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Shape {
    /// `amp * sgn(sin(2 pi f t))`, starting high at t = 0.
    Square { freq_hz: f64, amp_rad: Axes<f64> },
    /// `amp * sin(2 pi f t)`.
    Sine { freq_hz: f64, amp_rad: Axes<f64> },
    /// A constant set-point.
    Constant { value_rad: Axes<f64> },
}

impl Shape {
    pub fn raw(&self, t: f64) -> Axes<f64> {
        match *self {
            Shape::Square { freq_hz, amp_rad } => {
                let phase = (t * freq_hz).fract();
                let s = if phase < 0.5 { 1.0 } else { -1.0 };
                amp_rad * s
            }
            Shape::Sine { freq_hz, amp_rad } => {
                amp_rad * (2.0 * std::f64::consts::PI * freq_hz * t).sin()
            }
            Shape::Constant { value_rad } => value_rad,
        }
    }

    fn needs_prefilter(&self) -> bool {
        !matches!(self, Shape::Sine { .. })
    }
}

/// One tick's reference.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct RefSample {
    /// The raw signal (what indices compare against).
    pub raw: Axes<f64>,
    /// `x1d`, rad.
    pub pos: Axes<f64>,
    /// `x1d'`, rad/s.
    pub vel: Axes<f64>,
    /// `x1d''`, rad/s^2.
    pub acc: Axes<f64>,
}

#[derive(Debug, Clone, Copy)]
pub struct ReferenceGenerator {
    shape: Shape,
    dt: f64,
    prefilter: Option<Axes<DiscreteLti<3>>>,
    state: Axes<SVector<f64, 3>>,
    next_k: u64,
}

impl ReferenceGenerator {
    /// `prefilter_omega` (rad/s per axis) sets the prefilter's speed where one is used.
    pub fn new(shape: Shape, prefilter_omega: Axes<f64>, dt: f64) -> Result<Self, LtiError> {
        let prefilter = if shape.needs_prefilter() {
            let f = |w: f64| {
                let (a, b) = third_order_prefilter(w);
                DiscreteLti::zoh(a, b, dt)
            };
            Some(Axes::new(f(prefilter_omega.h)?, f(prefilter_omega.v)?))
        } else {
            None
        };
        Ok(Self {
            shape,
            dt,
            prefilter,
            state: Axes::splat(SVector::zeros()),
            next_k: 0,
        })
    }

    /// Starts the prefilter at rest at `angle` (the rig's measured angles), at tick `k`.
    pub fn reset(&mut self, angle: Axes<f64>, k: u64) {
        self.state = angle.map(|a| SVector::from([a, 0.0, 0.0]));
        self.next_k = k;
    }

    /// The reference at tick `k`. Ticks are expected in order; a gap (missed ticks) is caught
    /// up by stepping the prefilter through it, so the reference never depends on timing.
    #[inline]
    pub fn sample(&mut self, k: u64) -> RefSample {
        while self.next_k < k {
            self.advance(self.next_k);
        }
        let t = k as f64 * self.dt;
        let raw = self.shape.raw(t);
        let out = match (self.shape, self.prefilter) {
            (Shape::Sine { freq_hz, amp_rad }, _) => {
                let w = 2.0 * std::f64::consts::PI * freq_hz;
                let (s, c) = (w * t).sin_cos();
                RefSample {
                    raw,
                    pos: amp_rad * s,
                    vel: amp_rad * (w * c),
                    acc: amp_rad * (-w * w * s),
                }
            }
            _ => RefSample {
                raw,
                pos: Axes::new(self.state.h[0], self.state.v[0]),
                vel: Axes::new(self.state.h[1], self.state.v[1]),
                acc: Axes::new(self.state.h[2], self.state.v[2]),
            },
        };
        if self.next_k == k {
            self.advance(k);
        }
        out
    }

    fn advance(&mut self, k: u64) {
        if let Some(f) = &self.prefilter {
            let raw = self.shape.raw(k as f64 * self.dt);
            f.h.step(&mut self.state.h, raw.h);
            f.v.step(&mut self.state.v, raw.v);
        }
        self.next_k = k + 1;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn square_wave_levels() {
        let s = Shape::Square {
            freq_hz: 0.025,
            amp_rad: Axes::new(0.5, 0.2),
        };
        assert_eq!(s.raw(0.0), Axes::new(0.5, 0.2));
        assert_eq!(s.raw(19.999), Axes::new(0.5, 0.2));
        assert_eq!(s.raw(20.0), Axes::new(-0.5, -0.2));
        assert_eq!(s.raw(40.0), Axes::new(0.5, 0.2));
    }

    #[test]
    fn prefiltered_square_is_smooth_and_consistent() {
        let dt = 1e-3;
        let s = Shape::Square {
            freq_hz: 0.025,
            amp_rad: Axes::new(0.5, 0.2),
        };
        let mut g = ReferenceGenerator::new(s, Axes::splat(2.0), dt).unwrap();
        g.reset(Axes::new(0.0, -0.5), 0);
        let mut prev = g.sample(0);
        for k in 1..19_999u64 {
            let r = g.sample(k);
            // Velocity is the derivative of position (to discretisation accuracy).
            let fd = (r.pos.v - prev.pos.v) / dt;
            assert!((fd - 0.5 * (r.vel.v + prev.vel.v)).abs() < 1e-3, "k={k}");
            prev = r;
        }
        assert!((prev.pos.h - 0.5).abs() < 1e-4 && (prev.pos.v - 0.2).abs() < 1e-4);
    }

    #[test]
    fn gap_is_caught_up() {
        let s = Shape::Constant {
            value_rad: Axes::new(1.0, 0.0),
        };
        let mut a = ReferenceGenerator::new(s, Axes::splat(2.0), 1e-3).unwrap();
        let mut b = a;
        a.reset(Axes::splat(0.0), 0);
        b.reset(Axes::splat(0.0), 0);
        for k in 0..100 {
            a.sample(k);
        }
        b.sample(0);
        assert_eq!(a.sample(100), b.sample(100));
    }
}
