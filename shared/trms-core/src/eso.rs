//! A model-based state observer for one angle: the alternative to differentiating encoder
//! counts.
//!
//! The angle obeys `x1' = x2`, `x2' = a + w` with `a` the acceleration the model predicts
//! from the estimated state and the applied duty (known) and `w` what the model misses
//! (unknown, slowly varying: an extended state). A linear observer of `(x1, x2, w)` on the
//! measured angle, in current-estimator form (each estimate uses the measurement of its own
//! tick), with all three error poles at `exp(-omega T)`: a quantization step of one count
//! moves the rate estimate by a smooth blip of about `q omega`, not by the sample-rate jitter
//! a sliding mode differentiator answers it with. The gains come from Ackermann's formula at
//! construction.
//!
//! After a reset the unmodelled acceleration is unknown (it starts at zero), and on a rig
//! the model gets wrong it is largest at the start: a tail-heavy beam the model expects to
//! fall rises at once. An observer slow enough to smooth encoder counts then reports the
//! fall for a second or more while the beam rises, and the plan and the law act on it. So an
//! observer may start fast, as a Kalman filter starts with a large covariance, and fall back
//! to its steady bandwidth after a fixed number of ticks ([`Eso::with_start`]); the estimate
//! is continuous across the switch, only the gains change.

use nalgebra::{Matrix3, Vector3};

/// One axis' observer.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Eso {
    dt: f64,
    /// Correction gains of the current estimator.
    gain: [f64; 3],
    /// The prediction for the next measurement's tick: angle, rate, unmodelled acceleration.
    pred: [f64; 3],
    /// The estimate of the last tick.
    est: [f64; 3],
    /// Gains of the start phase, and its length in ticks (0: none).
    start_gain: [f64; 3],
    start_ticks: u64,
    /// Ticks of the start phase left.
    start_left: u64,
}

impl Eso {
    /// `bandwidth_rad_s`: the error poles' speed `omega` (all three at `exp(-omega dt)`).
    pub fn new(bandwidth_rad_s: f64, dt: f64) -> Self {
        let gain = Self::gains(bandwidth_rad_s, dt);
        Self {
            dt,
            gain,
            pred: [0.0; 3],
            est: [0.0; 3],
            start_gain: gain,
            start_ticks: 0,
            start_left: 0,
        }
    }

    /// The same observer with a start phase: after each [`Eso::reset`], the poles at
    /// `bandwidth_rad_s` for the first `ticks` corrections.
    pub fn with_start(self, bandwidth_rad_s: f64, ticks: u64) -> Self {
        Self {
            start_gain: Self::gains(bandwidth_rad_s, self.dt),
            start_ticks: ticks,
            ..self
        }
    }

    /// The current estimator's gains that put all three error poles at `exp(-omega dt)`.
    fn gains(bandwidth_rad_s: f64, dt: f64) -> [f64; 3] {
        let t = dt;
        let a = Matrix3::new(1.0, t, t * t / 2.0, 0.0, 1.0, t, 0.0, 0.0, 1.0);
        let c = nalgebra::RowVector3::new(1.0, 0.0, 0.0);
        let o = Matrix3::from_rows(&[c, c * a, c * a * a]);
        let beta = (-bandwidth_rad_s * dt).exp();
        let i = Matrix3::identity();
        // phi(A) = (A - beta I)^3.
        let m = a - i * beta;
        let phi = m * m * m;
        let l_pred = phi
            * o.try_inverse()
                .expect("the observability matrix of a chain of integrators")
            * Vector3::new(0.0, 0.0, 1.0);
        let l = a.try_inverse().expect("A is unit upper triangular") * l_pred;
        [l[0], l[1], l[2]]
    }

    /// Starts at `angle` with `rate` and nothing unmodelled.
    pub fn reset(&mut self, angle: f64, rate: f64) {
        self.pred = [angle, rate, 0.0];
        self.est = self.pred;
        self.start_left = self.start_ticks;
    }

    /// The measurement of this tick: returns the corrected `(angle, rate)`.
    #[inline]
    pub fn correct(&mut self, y: f64) -> (f64, f64) {
        let e = y - self.pred[0];
        let gain = if self.start_left > 0 {
            self.start_left -= 1;
            self.start_gain
        } else {
            self.gain
        };
        self.est = std::array::from_fn(|i| self.pred[i] + gain[i] * e);
        (self.est[0], self.est[1])
    }

    /// Predicts the next tick with the model's acceleration `a` over this one.
    #[inline]
    pub fn predict(&mut self, a: f64) {
        let t = self.dt;
        let acc = a + self.est[2];
        self.pred = [
            self.est[0] + t * self.est[1] + t * t / 2.0 * acc,
            self.est[1] + t * acc,
            self.est[2],
        ];
    }

    /// The unmodelled acceleration estimate, rad/s^2.
    pub fn unmodelled(&self) -> f64 {
        self.est[2]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The error dynamics have the designed poles: a constant unmodelled acceleration is
    /// found and an initial rate error decays like exp(-omega t) (three poles: by 10 / omega
    /// it is far below 1 %).
    #[test]
    fn errors_decay_at_the_designed_rate() {
        let (w, dt) = (10.0, 1e-3);
        let mut o = Eso::new(w, dt);
        o.reset(0.0, 0.5);
        // Truth: at rest, with an unmodelled acceleration of 0.3 rad/s^2 the model misses.
        let (mut x1, mut x2) = (0.0, 0.0);
        let mut worst_late: f64 = 0.0;
        for k in 0..3000 {
            let (_, r) = o.correct(x1);
            if k as f64 * dt > 1.0 {
                worst_late = worst_late.max((r - x2).abs());
            }
            o.predict(0.0);
            x1 += dt * x2 + dt * dt / 2.0 * 0.3;
            x2 += dt * 0.3;
        }
        assert!(worst_late < 5e-3, "rate error {worst_late} after 10/omega");
        assert!((o.unmodelled() - 0.3).abs() < 1e-3, "{}", o.unmodelled());
    }

    /// A start phase finds what the model misses at its own, faster rate, then hands over to
    /// the steady gains (the estimate continues across the switch), and each reset starts
    /// the phase again.
    #[test]
    fn a_start_phase_converges_faster_then_falls_back() {
        let dt = 1e-3;
        // Rate errors of a run from rest with 2 rad/s^2 the model misses.
        let run = |o: &mut Eso, ticks: usize| -> Vec<f64> {
            o.reset(0.0, 0.0);
            let (mut x1, mut x2) = (0.0, 0.0);
            (0..ticks)
                .map(|_| {
                    let (_, r) = o.correct(x1);
                    o.predict(0.0);
                    let err = (r - x2).abs();
                    x1 += dt * x2 + dt * dt / 2.0 * 2.0;
                    x2 += dt * 2.0;
                    err
                })
                .collect()
        };
        let mut plain = Eso::new(3.0, dt);
        let mut boosted = Eso::new(3.0, dt).with_start(12.0, 1000);
        let (p, b) = (run(&mut plain, 1500), run(&mut boosted, 1500));
        assert!(b[500] < 0.2 * p[500], "at 0.5 s: {} vs {}", b[500], p[500]);
        // The phase is the fast observer for exactly its ticks, then it is not.
        let fast = run(&mut Eso::new(12.0, dt), 1001);
        assert_eq!(b[..1000], fast[..1000]);
        assert_ne!(b[1000], fast[1000]);
        // After the phase, the steady gains: from the same state, the same estimates.
        assert_eq!(boosted.start_left, 0);
        plain.pred = boosted.pred;
        plain.est = boosted.est;
        for k in 0..100 {
            let y = 0.01 * k as f64;
            assert_eq!(plain.correct(y), boosted.correct(y));
            plain.predict(0.1);
            boosted.predict(0.1);
        }
        // A reset starts the phase again.
        assert_eq!(run(&mut boosted, 1500), b);
        // No phase is the plain observer, bit for bit.
        let mut none = Eso::new(3.0, dt).with_start(12.0, 0);
        assert_eq!(run(&mut none, 1500), run(&mut Eso::new(3.0, dt), 1500));
    }

    /// A known acceleration is followed without error: the exact solution is a fixed point.
    #[test]
    fn a_fully_modelled_motion_is_exact() {
        let dt = 1e-3;
        let mut o = Eso::new(5.0, dt);
        let f = |t: f64| 0.4 * (1.3 * t).sin();
        let df = |t: f64| 0.52 * (1.3 * t).cos();
        let d2f = |t: f64| -0.676 * (1.3 * t).sin();
        o.reset(f(0.0), df(0.0));
        let mut worst: f64 = 0.0;
        for k in 0..20_000 {
            let t = k as f64 * dt;
            let (_, r) = o.correct(f(t));
            worst = worst.max((r - df(t)).abs());
            // The mean acceleration over the tick (the model's, exactly).
            o.predict(d2f(t + dt / 2.0));
        }
        assert!(worst < 1e-3, "rate error {worst}");
    }

    /// Against quantized angles the rate estimate is smooth: its total variation is a small
    /// fraction of the second-order Levant differentiator's on the same signal (7.6x less
    /// measured at 5 rad/s).
    #[test]
    fn quantized_angles_give_a_smooth_rate() {
        let dt = 1e-3;
        let q = 2.0 * std::f64::consts::PI / 4096.0;
        let f = |t: f64| 0.2 * (0.157 * t).sin();
        let mut o = Eso::new(5.0, dt);
        let mut lev = crate::levant::Levant2::new(2.0, dt);
        o.reset(0.0, 0.2 * 0.157);
        lev.reset(0.0, 0.2 * 0.157);
        let (mut tv_o, mut tv_l) = (0.0, 0.0);
        let (mut po, mut pl) = (0.0, 0.0);
        for k in 0..20_000 {
            let t = k as f64 * dt;
            let y = (f(t) / q).round() * q;
            let (_, r) = o.correct(y);
            o.predict(-0.2 * 0.157 * 0.157 * (0.157 * t).sin());
            let l = lev.step(y);
            if k > 5000 {
                tv_o += (r - po).abs();
                tv_l += (l - pl).abs();
            }
            po = r;
            pl = l;
        }
        assert!(tv_o * 5.0 < tv_l, "observer {tv_o}, Levant {tv_l}");
    }
}
