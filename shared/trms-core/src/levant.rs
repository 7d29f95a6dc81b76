//! Levant's robust exact differentiators, discretised by explicit Euler at the sample time.
//!
//! First order (paper eq. 57): `z0' = -mu1 |z0 - f|^(1/2) sgn(z0 - f) + z1`,
//! `z1' = -mu2 sgn(z0 - f)`, with `mu1 = 1.5 sqrt(L)`, `mu2 = 1.1 L` and `L >= |f''|`. Its
//! accuracy is about `L tau^2` on `z0` and `L tau` on `z1` with sample time `tau`.
//!
//! Second order (Levant 2003, `n = 2`, gains 2, 1.5, 1.1) estimates `f'` with accuracy about
//! `L^(1/3) eps^(2/3)` from measurement noise `eps` (against `L^(1/2) eps^(1/2)` for the first
//! order), which matters for quantized encoder angles. `L` then bounds `|f'''|`.

use serde::{Deserialize, Serialize};

/// The sign function of sliding mode theory: `sgn(0) = 0` (unlike `f64::signum`).
#[inline]
pub fn sgn(x: f64) -> f64 {
    if x > 0.0 {
        1.0
    } else if x < 0.0 {
        -1.0
    } else {
        0.0
    }
}

/// First-order Levant differentiator.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Levant1 {
    mu1: f64,
    mu2: f64,
    dt: f64,
    /// Estimate of the signal.
    pub z0: f64,
    /// Estimate of its derivative.
    pub z1: f64,
}

impl Levant1 {
    /// `lipschitz` bounds `|f''|`; the standard gains follow from it.
    pub fn new(lipschitz: f64, dt: f64) -> Self {
        Self {
            mu1: 1.5 * lipschitz.sqrt(),
            mu2: 1.1 * lipschitz,
            dt,
            z0: 0.0,
            z1: 0.0,
        }
    }

    /// Starts at the signal with zero (or a known) derivative, so the first steps do not kick.
    pub fn reset(&mut self, f: f64, derivative: f64) {
        self.z0 = f;
        self.z1 = derivative;
    }

    /// One sample; returns the derivative estimate.
    #[inline]
    pub fn step(&mut self, f: f64) -> f64 {
        self.step_with_input(f, 0.0)
    }

    /// One sample when part of `f''` is known (`known_f2`, e.g. from a model): the
    /// differentiator then only has to follow the unknown rest, so `L` bounds
    /// `|f'' - known_f2|` and can be much smaller, which means much less noise.
    #[inline]
    pub fn step_with_input(&mut self, f: f64, known_f2: f64) -> f64 {
        let e = self.z0 - f;
        let z0_dot = -self.mu1 * e.abs().sqrt() * sgn(e) + self.z1;
        let z1_dot = -self.mu2 * sgn(e) + known_f2;
        self.z0 += self.dt * z0_dot;
        self.z1 += self.dt * z1_dot;
        self.z1
    }
}

/// Second-order Levant differentiator (estimates `f`, `f'`, `f''`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Levant2 {
    /// Gains 2 L^(1/3), 1.5 L^(1/2), 1.1 L, precomputed.
    k0: f64,
    k1: f64,
    k2: f64,
    dt: f64,
    pub z0: f64,
    pub z1: f64,
    pub z2: f64,
}

impl Levant2 {
    /// `lipschitz` bounds `|f'''|`.
    pub fn new(lipschitz: f64, dt: f64) -> Self {
        Self {
            k0: 2.0 * lipschitz.cbrt(),
            k1: 1.5 * lipschitz.sqrt(),
            k2: 1.1 * lipschitz,
            dt,
            z0: 0.0,
            z1: 0.0,
            z2: 0.0,
        }
    }

    pub fn reset(&mut self, f: f64, derivative: f64) {
        self.z0 = f;
        self.z1 = derivative;
        self.z2 = 0.0;
    }

    #[inline]
    pub fn step(&mut self, f: f64) -> f64 {
        self.step_with_input(f, 0.0)
    }

    /// As [`Levant1::step_with_input`]: `known_f2` is the known part of `f''`; `z2` then
    /// estimates the unknown rest and `L` bounds its derivative.
    #[inline]
    pub fn step_with_input(&mut self, f: f64, known_f2: f64) -> f64 {
        let e0 = self.z0 - f;
        // |e|^(2/3) as cbrt(e^2): exact and much cheaper than powf.
        let v0 = -self.k0 * (e0 * e0).cbrt() * sgn(e0) + self.z1;
        let e1 = self.z1 - v0;
        let v1 = -self.k1 * e1.abs().sqrt() * sgn(e1) + self.z2 + known_f2;
        // `z2` estimates the unknown part of `f''`, `v1` the whole of it: the known input
        // belongs on `z2`'s side of the comparison, or the exact solution is not a fixed point.
        let v2 = -self.k2 * sgn(self.z2 + known_f2 - v1);
        self.z0 += self.dt * v0;
        self.z1 += self.dt * v1;
        self.z2 += self.dt * v2;
        self.z1
    }
}

/// Which differentiator estimates the angle rates.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum DifferentiatorOrder {
    /// Paper eq. 57.
    First,
    /// Less sensitive to encoder quantization; the default for angle rates.
    #[default]
    Second,
}

/// A differentiator of either order, chosen by configuration (enum dispatch: no allocation,
/// no virtual call).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Differentiator {
    First(Levant1),
    Second(Levant2),
}

impl Differentiator {
    pub fn new(order: DifferentiatorOrder, lipschitz: f64, dt: f64) -> Self {
        match order {
            DifferentiatorOrder::First => Self::First(Levant1::new(lipschitz, dt)),
            DifferentiatorOrder::Second => Self::Second(Levant2::new(lipschitz, dt)),
        }
    }
    pub fn reset(&mut self, f: f64, derivative: f64) {
        match self {
            Self::First(d) => d.reset(f, derivative),
            Self::Second(d) => d.reset(f, derivative),
        }
    }
    #[inline]
    pub fn step(&mut self, f: f64) -> f64 {
        self.step_with_input(f, 0.0)
    }
    #[inline]
    pub fn step_with_input(&mut self, f: f64, known_f2: f64) -> f64 {
        match self {
            Self::First(d) => d.step_with_input(f, known_f2),
            Self::Second(d) => d.step_with_input(f, known_f2),
        }
    }
    /// Current estimate of the signal itself (filtered).
    pub fn value(&self) -> f64 {
        match self {
            Self::First(d) => d.z0,
            Self::Second(d) => d.z0,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// On f = A sin(w t), |f''| <= A w^2 = L. After convergence, the first-order estimate of
    /// f' must be within a small multiple of L*tau (the theoretical accuracy order).
    #[test]
    fn first_order_accuracy_on_sine() {
        let (amp, w, dt) = (0.5, 2.0, 1e-3);
        let l = amp * w * w;
        let mut d = Levant1::new(l, dt);
        d.reset(0.0, 0.0);
        let mut worst: f64 = 0.0;
        for k in 0..20_000 {
            let t = k as f64 * dt;
            let z1 = d.step(amp * (w * t).sin());
            // z1 after the step estimates f' at t (Euler lag of one sample allowed below).
            if t > 5.0 {
                worst = worst.max((z1 - amp * w * (w * t).cos()).abs());
            }
        }
        let bound = 10.0 * l * dt + amp * w * w * dt; // constant * L tau plus one-sample lag
        assert!(worst < bound, "worst {worst} vs bound {bound}");
        // And it is a real differentiator: far better than the signal amplitude.
        assert!(worst < 0.02);
    }

    #[test]
    fn first_order_error_shrinks_with_sample_time() {
        let run = |dt: f64| {
            let mut d = Levant1::new(2.0, dt);
            let mut worst: f64 = 0.0;
            let n = (10.0 / dt) as usize;
            for k in 0..n {
                let t = k as f64 * dt;
                let z1 = d.step(0.5 * (2.0 * t).sin());
                if t > 5.0 {
                    worst = worst.max((z1 - (2.0 * t).cos()).abs());
                }
            }
            worst
        };
        let (coarse, fine) = (run(4e-3), run(1e-3));
        assert!(fine < coarse * 0.5, "coarse {coarse}, fine {fine}");
    }

    #[test]
    fn second_order_differentiates_quantized_angle_better() {
        let dt = 1e-3;
        let q = 2.0 * std::f64::consts::PI / 4096.0;
        let f = |t: f64| 0.5 * (0.157 * t).sin() + 0.2 * (1.1 * t).sin();
        let df = |t: f64| 0.5 * 0.157 * (0.157 * t).cos() + 0.22 * (1.1 * t).cos();
        let mut d1 = Levant1::new(2.0, dt);
        let mut d2 = Levant2::new(2.0, dt);
        let (mut e1, mut e2) = (0.0f64, 0.0f64);
        for k in 0..30_000 {
            let t = k as f64 * dt;
            let y = (f(t) / q).round() * q;
            let (a, b) = (d1.step(y), d2.step(y));
            if t > 5.0 {
                e1 += (a - df(t)).powi(2);
                e2 += (b - df(t)).powi(2);
            }
        }
        assert!(
            e2 < e1,
            "second order rms^2 {e2} should beat first order {e1}"
        );
    }

    /// With the whole of `f''` known (`known_f2 = f''`), the exact solution (`z0 = f`,
    /// `z1 = f'`, `z2 = 0`: nothing unknown) must be a fixed point, so the rate error stays at
    /// the discretisation level, as small as without any input on a slow signal. The input
    /// must therefore enter the last error as `z2 + known_f2 - v1`; comparing `z2 - v1`
    /// makes `z2` chase `-known_f2` and leaves a rate error of 0.08-0.25 rad/s here.
    #[test]
    fn second_order_with_the_whole_input_known_is_exact() {
        let (amp, w, dt) = (0.5, 2.0, 1e-3);
        let f = |t: f64| amp * (w * t).sin();
        let df = |t: f64| amp * w * (w * t).cos();
        let d2f = |t: f64| -amp * w * w * (w * t).sin();
        let mut d = Levant2::new(0.5, dt);
        d.reset(f(0.0), df(0.0));
        let mut worst: f64 = 0.0;
        for k in 1..=20_000 {
            let t = k as f64 * dt;
            // The input of the interval that ends at this sample.
            let z1 = d.step_with_input(f(t), d2f(t - dt));
            if t > 2.0 {
                worst = worst.max((z1 - df(t)).abs());
            }
        }
        assert!(
            worst < 0.01,
            "rate error {worst} with the input fully known"
        );
        // The first-order differentiator with its input known is exact too.
        let mut d1 = Levant1::new(0.5, dt);
        d1.reset(f(0.0), df(0.0));
        let mut worst1: f64 = 0.0;
        for k in 1..=20_000 {
            let t = k as f64 * dt;
            let z1 = d1.step_with_input(f(t), d2f(t - dt));
            if t > 2.0 {
                worst1 = worst1.max((z1 - df(t)).abs());
            }
        }
        assert!(worst1 < 0.01, "first order: rate error {worst1}");
    }
}
