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

/// Most steps a [`Steps`] sequence holds (fixed storage: the shape is `Copy`).
pub const MAX_STEPS: usize = 16;

/// A piecewise-constant reference: `levels[i]` from `starts_s[i]` (increasing, the first 0) to
/// the next start.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Steps {
    starts_s: [f64; MAX_STEPS],
    levels: [Axes<f64>; MAX_STEPS],
    count: usize,
}

impl Steps {
    /// `None` unless there are 1 to [`MAX_STEPS`] steps, the first at 0 and the starts
    /// strictly increasing and finite.
    pub fn new(steps: &[(f64, Axes<f64>)]) -> Option<Self> {
        let ok = !steps.is_empty()
            && steps.len() <= MAX_STEPS
            && steps[0].0 == 0.0
            && steps.windows(2).all(|w| w[1].0 > w[0].0)
            && steps.iter().all(|(t, l)| t.is_finite() && l.is_finite());
        ok.then(|| {
            let mut s = Self {
                starts_s: [f64::INFINITY; MAX_STEPS],
                levels: [Axes::splat(0.0); MAX_STEPS],
                count: steps.len(),
            };
            for (i, (t, l)) in steps.iter().enumerate() {
                s.starts_s[i] = *t;
                s.levels[i] = *l;
            }
            s
        })
    }

    /// Index of the step in force at `t` (the first before 0).
    fn index(&self, t: f64) -> usize {
        self.starts_s[..self.count]
            .partition_point(|&s| s <= t)
            .saturating_sub(1)
    }

    pub fn len(&self) -> usize {
        self.count
    }

    pub fn is_empty(&self) -> bool {
        self.count == 0
    }

    /// `(start, level)` of step `i`.
    pub fn get(&self, i: usize) -> Option<(f64, Axes<f64>)> {
        (i < self.count).then(|| (self.starts_s[i], self.levels[i]))
    }
}

/// The raw reference.
// The steps' fixed storage keeps the shape `Copy` and its use free of allocation.
#[allow(clippy::large_enum_variant)]
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Shape {
    /// `amp * sgn(sin(2 pi f t))`, starting high at t = 0.
    Square { freq_hz: f64, amp_rad: Axes<f64> },
    /// `amp * sin(2 pi f t)`.
    Sine { freq_hz: f64, amp_rad: Axes<f64> },
    /// A constant set-point.
    Constant { value_rad: Axes<f64> },
    /// A sequence of set-points.
    Steps(Steps),
}

/// The part of the reference a planner may know at one instant: the segment in force, never
/// the next one. A hold lasts, as far as anyone can tell, for ever; so does a sine.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Segment {
    Hold { level_rad: Axes<f64> },
    Sine { freq_hz: f64, amp_rad: Axes<f64> },
}

impl Segment {
    /// The segment's value at `t` (a hold's level at any `t`).
    #[inline]
    pub fn at(&self, t: f64) -> Axes<f64> {
        match *self {
            Segment::Hold { level_rad } => level_rad,
            Segment::Sine { freq_hz, amp_rad } => {
                amp_rad * (2.0 * std::f64::consts::PI * freq_hz * t).sin()
            }
        }
    }
}

impl Shape {
    pub fn raw(&self, t: f64) -> Axes<f64> {
        self.segment(t).1.at(t)
    }

    /// The segment in force at `t` and its index (which changes exactly when a new segment
    /// starts).
    pub fn segment(&self, t: f64) -> (u64, Segment) {
        match *self {
            Shape::Square { freq_hz, amp_rad } => {
                let half = (2.0 * t * freq_hz).floor();
                let phase = (t * freq_hz).fract();
                let s = if phase < 0.5 { 1.0 } else { -1.0 };
                (
                    half.max(0.0) as u64,
                    Segment::Hold {
                        level_rad: amp_rad * s,
                    },
                )
            }
            Shape::Sine { freq_hz, amp_rad } => (0, Segment::Sine { freq_hz, amp_rad }),
            Shape::Constant { value_rad } => (
                0,
                Segment::Hold {
                    level_rad: value_rad,
                },
            ),
            Shape::Steps(s) => {
                let i = s.index(t);
                (
                    i as u64,
                    Segment::Hold {
                        level_rad: s.levels[i],
                    },
                )
            }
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

    /// The segment of the raw reference in force at tick `k` (what a planner may know).
    #[inline]
    pub fn segment(&self, k: u64) -> (u64, Segment) {
        self.shape.segment(k as f64 * self.dt)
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
            self.advance_on(k, raw);
        }
        out
    }

    fn advance(&mut self, k: u64) {
        if self.prefilter.is_some() {
            self.advance_on(k, self.shape.raw(k as f64 * self.dt));
        } else {
            self.next_k = k + 1;
        }
    }

    /// [`ReferenceGenerator::advance`] with the raw reference at tick `k` known (the square
    /// wave's segment, looked up once a tick instead of twice).
    #[inline]
    fn advance_on(&mut self, k: u64, raw: Axes<f64>) {
        if let Some(f) = &self.prefilter {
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
    fn segments_change_exactly_at_the_steps() {
        let sq = Shape::Square {
            freq_hz: 0.025,
            amp_rad: Axes::new(0.5, 0.2),
        };
        assert_eq!(sq.segment(19.999).0, 0);
        assert_eq!(sq.segment(20.0).0, 1);
        assert_eq!(sq.segment(45.0).0, 2);
        let st = Steps::new(&[(0.0, Axes::new(0.1, 0.0)), (3.0, Axes::new(-0.2, 0.1))]).unwrap();
        let sh = Shape::Steps(st);
        assert_eq!(sh.raw(2.999), Axes::new(0.1, 0.0));
        assert_eq!(
            sh.segment(3.0),
            (
                1,
                Segment::Hold {
                    level_rad: Axes::new(-0.2, 0.1)
                }
            )
        );
        assert_eq!(sh.raw(100.0), Axes::new(-0.2, 0.1));
        assert!(Steps::new(&[]).is_none());
        assert!(Steps::new(&[(1.0, Axes::splat(0.0))]).is_none());
        assert!(Steps::new(&[(0.0, Axes::splat(0.0)), (0.0, Axes::splat(1.0))]).is_none());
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
