//! The rotors' thrust gain, estimated on line from the SMDO's disturbance estimate.
//!
//! What the model gets wrong about a rig is mostly its geometry (`trms robust`: given the
//! truth's masses and lengths, the feasible truths' H+V p90 falls from 1.6x / 2.0x nominal
//! to 1.2x / 1.4x, docs/control.md). Geometry enters the equations in two ways: as a balance
//! (gravity's torque, which the SMDO's disturbance estimate already carries into the plan)
//! and as the gain from thrust to angular acceleration (`l / J`, times the thrust map's
//! scale), which no disturbance estimate can stand in for: a truth with 30 % more gain than
//! the model answers every correction 30 % harder, and through the main rotor's 1.4 s lag
//! that is an oscillation that grows (sample 141 of seed 1).
//!
//! The SMDO estimates `-d`, the acceleration the model misses, through its 4th-order filter
//! `F = 1 / (gamma s + 1)^4`. If the truth's thrust acceleration is `k` times the model's
//! `a_T = g1 rho1(x3)` and the rest of the miss is a balance error `b` in the shape `c` (the
//! cosine of the pitch; 1 in yaw), then `d = (k - 1) a_T + b c` and, `k` and `b` being
//! constants, `F[d] = (k - 1) F[a_T] + b F[c]`. The regressors go through the SMDO's own
//! filter, so the estimate's lag is no error; an exponentially weighted least-squares fit
//! of the two gives `k` and `b`, with a ridge that pulls `k` toward the model's 1 when the
//! regressors do not tell the two apart (a beam held still: `a_T` balances `c`).
//!
//! The gain is used by the plan (its thrust scale) and by the SMDO-SMC's feedback (which
//! divides by the gain it believes); the balance share of the disturbance stays with the
//! plan's disturbance as before. Disabled, nothing changes bit for bit.

use crate::axes::Axes;
use crate::lti::{fourth_order_lowpass, DiscreteLti, LtiError};
use nalgebra::SVector;
use serde::{Deserialize, Serialize};
use thiserror::Error;

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AdaptConfig {
    /// Estimate the thrust gain per axis (only with a plan: the plan and the SMDO-SMC use it).
    pub enabled: bool,
    /// The fit's memory (its forgetting time constant), s.
    pub memory_s: Axes<f64>,
    /// The ridge toward the model's gain, in (rad/s^2)^2 s: how much evidence of
    /// the thrust acceleration's own variation it takes to move the gain.
    pub prior: Axes<f64>,
    /// The range the gain is held in (as a factor of the model's).
    pub gain_min: f64,
    pub gain_max: f64,
    /// No estimate is used before this long after a (re)start, s: the SMDO converges first.
    pub settle_s: f64,
    /// Time constant of the fit's filter (twice, on every signal), s.
    pub fit_filter_s: f64,
}

impl Default for AdaptConfig {
    fn default() -> Self {
        Self {
            enabled: true,
            memory_s: Axes::splat(10.0),
            prior: Axes::splat(1.0),
            gain_min: 0.6,
            gain_max: 1.6,
            settle_s: 3.0,
            fit_filter_s: 0.3,
        }
    }
}

#[derive(Debug, Clone, PartialEq, Error)]
pub enum AdaptError {
    #[error("adapt.{0} must be positive and finite, got {1}")]
    NotPositive(&'static str, f64),
    #[error("adapt.gain_min..gain_max must be a range around 1, got {0}..{1}")]
    Range(f64, f64),
}

impl AdaptConfig {
    pub fn validate(&self) -> Result<(), AdaptError> {
        let pos = |name, x: f64| {
            if x.is_finite() && x > 0.0 {
                Ok(())
            } else {
                Err(AdaptError::NotPositive(name, x))
            }
        };
        pos("memory_s.h", self.memory_s.h)?;
        pos("memory_s.v", self.memory_s.v)?;
        pos("prior.h", self.prior.h)?;
        pos("prior.v", self.prior.v)?;
        pos("fit_filter_s", self.fit_filter_s)?;
        if !(self.settle_s.is_finite() && self.settle_s >= 0.0) {
            return Err(AdaptError::NotPositive("settle_s", self.settle_s));
        }
        let range = self.gain_min > 0.0 && self.gain_min <= 1.0;
        if !(range && self.gain_max >= 1.0 && self.gain_max.is_finite()) {
            return Err(AdaptError::Range(self.gain_min, self.gain_max));
        }
        Ok(())
    }
}

/// One axis's weighted least-squares fit of `y = e a + b c` (`e = k - 1`).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
struct Fit {
    /// The information matrix `[aa, ac, cc]` and the moments `[ay, cy]`.
    info: [f64; 3],
    moment: [f64; 2],
}

impl Fit {
    /// Adds one sample with weight 1 after forgetting by `keep`; `ridge` is the prior's share
    /// of this tick (so the ridge stays at `prior` as the data are forgotten). The balance
    /// gets a ridge a thousand times weaker, which only keeps the matrix invertible: a beam
    /// held still is explained by its balance, not by its gain.
    #[inline]
    fn add(&mut self, keep: f64, ridge: f64, a: f64, c: f64, y: f64) {
        let [aa, ac, cc] = self.info;
        self.info = [
            keep * aa + a * a + ridge,
            keep * ac + a * c,
            keep * cc + c * c + ridge * 1e-3,
        ];
        self.moment = [keep * self.moment[0] + a * y, keep * self.moment[1] + c * y];
    }

    /// The gain error `e` of the fit (0 where it is singular).
    #[inline]
    fn gain_error(&self) -> f64 {
        let [aa, ac, cc] = self.info;
        let det = aa * cc - ac * ac;
        let e = (cc * self.moment[0] - ac * self.moment[1]) / det;
        if det > 0.0 && e.is_finite() {
            e
        } else {
            0.0
        }
    }
}

/// What the estimate needs of one tick, per axis, at the estimated state and the duty
/// applied over the last interval.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GainInputs {
    /// The estimated rates, rad/s.
    pub rate: Axes<f64>,
    /// The model's whole angular acceleration, rad/s^2.
    pub model_accel: Axes<f64>,
    /// Its thrust share `g1 rho1(x3)`, rad/s^2.
    pub thrust_accel: Axes<f64>,
    /// The balance error's shape: 1 in yaw, cos(pitch) in pitch.
    pub shape: Axes<f64>,
}

impl GainInputs {
    fn is_finite(&self) -> bool {
        self.rate.is_finite()
            && self.model_accel.is_finite()
            && self.thrust_accel.is_finite()
            && self.shape.is_finite()
    }
}

/// A critically damped second-order low-pass `1 / (tau s + 1)^2` (two forward-Euler stages
/// at 1 ms against tau of a few tenths of a second: the fit sees every signal through the
/// same one, which is what matters).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
struct Lp2 {
    a: f64,
    b: f64,
}

impl Lp2 {
    #[inline]
    fn step(&mut self, alpha: f64, x: f64) -> f64 {
        self.a += alpha * (x - self.a);
        self.b += alpha * (self.a - self.b);
        self.b
    }
    fn at(x: f64) -> Self {
        Self { a: x, b: x }
    }
}

/// The on-line thrust-gain estimate of both axes.
#[derive(Debug, Clone)]
pub struct ThrustGain {
    cfg: AdaptConfig,
    /// The SMDO's filter and the thrust acceleration through it (the share of the SMDO's
    /// estimate that the gain explains).
    smdo_filter: Axes<DiscreteLti<4>>,
    smdo_thrust: Axes<SVector<f64, 4>>,
    /// The fit's filter, on the measured miss and on both regressors.
    alpha: f64,
    miss: Axes<Lp2>,
    thrust: Axes<Lp2>,
    shape: Axes<Lp2>,
    /// The last tick's inputs (the rate's change over an interval is the acceleration at its
    /// start).
    last: Option<GainInputs>,
    dt: f64,
    fit: Axes<Fit>,
    keep: Axes<f64>,
    ridge: Axes<f64>,
    settle_ticks: u64,
    ticks: u64,
    gain: Axes<f64>,
}

impl ThrustGain {
    /// `gamma_s` is the SMDO's filter time constant per axis (`observer.smdo_gamma_s`).
    pub fn new(cfg: AdaptConfig, gamma_s: Axes<f64>, dt: f64) -> Result<Self, LtiError> {
        let f = |g: f64| {
            let (a, b) = fourth_order_lowpass(g);
            DiscreteLti::zoh(a, b, dt)
        };
        let keep = cfg.memory_s.map(|m| (-dt / m).exp());
        Ok(Self {
            smdo_filter: Axes::new(f(gamma_s.h)?, f(gamma_s.v)?),
            smdo_thrust: Axes::splat(SVector::zeros()),
            alpha: (dt / cfg.fit_filter_s).min(1.0),
            miss: Axes::splat(Lp2::default()),
            thrust: Axes::splat(Lp2::default()),
            shape: Axes::splat(Lp2::default()),
            last: None,
            dt,
            fit: Axes::splat(Fit::default()),
            ridge: cfg.prior.zip(keep, |p, k| p * (1.0 - k)),
            keep,
            settle_ticks: (cfg.settle_s / dt).round() as u64,
            ticks: 0,
            gain: Axes::splat(1.0),
            cfg,
        })
    }

    /// Forgets everything: the gain is the model's until the fit has settled again.
    pub fn reset(&mut self, x: &GainInputs) {
        self.smdo_thrust = x.thrust_accel.map(|a| SVector::from([a, 0.0, 0.0, 0.0]));
        self.miss = Axes::splat(Lp2::default());
        self.thrust = x.thrust_accel.map(Lp2::at);
        self.shape = x.shape.map(Lp2::at);
        self.last = None;
        self.fit = Axes::splat(Fit::default());
        self.ticks = 0;
        self.gain = Axes::splat(1.0);
    }

    /// One tick. Non-finite inputs leave the fit as it is.
    #[inline]
    pub fn step(&mut self, x: &GainInputs) {
        if !x.is_finite() {
            return;
        }
        self.smdo_filter
            .h
            .step(&mut self.smdo_thrust.h, x.thrust_accel.h);
        self.smdo_filter
            .v
            .step(&mut self.smdo_thrust.v, x.thrust_accel.v);
        let Some(last) = self.last.replace(*x) else {
            return;
        };
        // What the model missed over the last interval: the rates' change less its
        // acceleration, and its regressors, all through the same filter.
        let miss = (x.rate - last.rate) / self.dt - last.model_accel;
        let (lo, hi, al) = (self.cfg.gain_min, self.cfg.gain_max, self.alpha);
        let y = Axes::new(self.miss.h.step(al, miss.h), self.miss.v.step(al, miss.v));
        let a = Axes::new(
            self.thrust.h.step(al, last.thrust_accel.h),
            self.thrust.v.step(al, last.thrust_accel.v),
        );
        let c = Axes::new(
            self.shape.h.step(al, last.shape.h),
            self.shape.v.step(al, last.shape.v),
        );
        self.fit.h.add(self.keep.h, self.ridge.h, a.h, c.h, y.h);
        self.fit.v.add(self.keep.v, self.ridge.v, a.v, c.v, y.v);
        let gain = self.fit.map_gain(lo, hi);
        self.ticks += 1;
        if self.ticks >= self.settle_ticks {
            self.gain = gain;
        }
    }

    /// The truth's thrust acceleration over the model's, per axis (1 until settled).
    #[inline]
    pub fn gain(&self) -> Axes<f64> {
        self.gain
    }

    /// The share of the SMDO's estimate of `d` that the gain explains, `(k - 1) F[a_T]`,
    /// rad/s^2: what the disturbance estimate holds beyond the balance once the gain is known.
    #[inline]
    pub fn explained(&self) -> Axes<f64> {
        (self.gain - Axes::splat(1.0)) * Axes::new(self.smdo_thrust.h[0], self.smdo_thrust.v[0])
    }
}

impl Axes<Fit> {
    fn map_gain(&self, lo: f64, hi: f64) -> Axes<f64> {
        Axes::new(
            (1.0 + self.h.gain_error()).clamp(lo, hi),
            (1.0 + self.v.gain_error()).clamp(lo, hi),
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const DT: f64 = 1e-3;

    fn on() -> AdaptConfig {
        AdaptConfig {
            enabled: true,
            ..AdaptConfig::default()
        }
    }

    /// Feeds `g` a rig whose thrust acceleration is `k` times the model's `a(t)` and whose
    /// balance differs by `b c(t)`, for `ticks` ticks; the model's other terms `f(t)` are known.
    fn drive(
        g: &mut ThrustGain,
        k: Axes<f64>,
        b: Axes<f64>,
        ticks: usize,
        signals: impl Fn(f64) -> (Axes<f64>, Axes<f64>, Axes<f64>),
    ) {
        let mut rate = Axes::splat(0.0);
        for i in 0..ticks {
            let (a, c, f) = signals(i as f64 * DT);
            let x = GainInputs {
                rate,
                model_accel: f + a,
                thrust_accel: a,
                shape: c,
            };
            if i == 0 {
                g.reset(&x);
            }
            g.step(&x);
            rate = rate + (f + k * a + b * c) * DT;
        }
    }

    /// A truth with 1.3x the model's pitch gain (0.8x in yaw) and a balance error: the fit
    /// finds both gains once the thrust has moved, and explains the SMDO's estimate by them.
    #[test]
    fn a_gain_and_a_balance_are_told_apart_once_the_thrust_moves() {
        let mut g = ThrustGain::new(on(), Axes::new(0.5, 0.15), DT).unwrap();
        let (k, b) = (Axes::new(0.8, 1.3), Axes::new(0.05, -1.5));
        drive(&mut g, k, b, 40_000, |t| {
            (
                Axes::new(0.4 * (0.9 * t).sin(), 2.7 + 0.8 * (0.5 * t).sin()),
                Axes::new(1.0, (0.2 * (0.3 * t).sin()).cos()),
                Axes::new(-0.1 * (0.9 * t).cos(), 0.3 * (0.7 * t).sin()),
            )
        });
        let est = g.gain();
        assert!((est.h - 0.8).abs() < 0.02, "yaw gain {}", est.h);
        assert!((est.v - 1.3).abs() < 0.02, "pitch gain {}", est.v);
        // The share explained is the gain error times the thrust through the SMDO's filter,
        // which has followed the pitch's mean thrust of about 2.7 rad/s^2.
        let e = g.explained();
        assert!(e.v > 0.3 * 1.8 && e.v < 0.3 * 3.6, "{}", e.v);
    }

    /// A beam held still (the thrust balancing the shape) says nothing about the gain: the
    /// ridge keeps it at the model's, and the balance takes the whole miss.
    #[test]
    fn without_excitation_the_gain_stays_the_models() {
        let mut g = ThrustGain::new(on(), Axes::new(1.91, 0.15), DT).unwrap();
        drive(
            &mut g,
            Axes::splat(1.0),
            Axes::new(0.1, 0.4),
            30_000,
            |_| {
                (
                    Axes::new(0.0, 2.77),
                    Axes::splat(1.0),
                    Axes::new(0.0, -2.77),
                )
            },
        );
        assert!((g.gain().v - 1.0).abs() < 0.01, "{}", g.gain().v);
        assert!((g.gain().h - 1.0).abs() < 0.01, "{}", g.gain().h);
    }

    #[test]
    fn it_waits_for_the_smdo_stays_in_range_and_ignores_bad_input() {
        let cfg = AdaptConfig {
            gain_max: 1.2,
            ..on()
        };
        let mut g = ThrustGain::new(cfg, Axes::splat(0.15), DT).unwrap();
        let settle = (cfg.settle_s / DT) as usize;
        drive(
            &mut g,
            Axes::splat(3.0),
            Axes::splat(0.0),
            settle - 1,
            |t| (Axes::splat(t.sin()), Axes::splat(1.0), Axes::splat(0.0)),
        );
        assert_eq!(g.gain(), Axes::splat(1.0), "before it settles");
        let mut g = ThrustGain::new(cfg, Axes::splat(0.15), DT).unwrap();
        drive(&mut g, Axes::splat(3.0), Axes::splat(0.0), 20_000, |t| {
            (Axes::splat(t.sin()), Axes::splat(1.0), Axes::splat(0.0))
        });
        assert_eq!(g.gain(), Axes::splat(1.2), "held at gain_max");
        let x = GainInputs {
            rate: Axes::splat(f64::NAN),
            model_accel: Axes::splat(0.0),
            thrust_accel: Axes::splat(0.0),
            shape: Axes::splat(1.0),
        };
        g.step(&x);
        assert_eq!(g.gain(), Axes::splat(1.2), "a NaN changes nothing");
    }

    #[test]
    fn bad_settings_are_rejected() {
        assert!(AdaptConfig::default().validate().is_ok());
        for bad in [
            AdaptConfig {
                gain_min: 1.1,
                ..on()
            },
            AdaptConfig {
                gain_max: f64::INFINITY,
                ..on()
            },
            AdaptConfig {
                memory_s: Axes::new(0.0, 10.0),
                ..on()
            },
            AdaptConfig {
                fit_filter_s: f64::NAN,
                ..on()
            },
            AdaptConfig {
                settle_s: -1.0,
                ..on()
            },
        ] {
            assert!(bad.validate().is_err(), "{bad:?}");
        }
    }
}
