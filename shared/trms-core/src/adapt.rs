//! The rotors' thrust gain, estimated on line from the rates the observer reports.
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
//! Per axis, what the model missed over each tick, the rates' change less the model's
//! acceleration, is fitted as `(k - 1) a_T + b c`: `a_T = g1 rho1(x3)` the model's thrust
//! acceleration, `c` the balance error's shape (the cosine of the pitch; 1 in yaw). All three
//! go through one second-order low-pass (the rate's change is noisy, and the filter's lag is
//! no error when every signal has it). An exponentially weighted least-squares fit gives `k`
//! and `b`, with a ridge that pulls `k` toward the model's 1 when the regressors do not tell
//! the two apart (a beam held still: `a_T` balances `c`). The SMDO's own estimate is no use
//! as the measured miss: its yaw filter (4 poles at 1.91 s) leaves nothing of the tail's
//! thrust to fit.
//!
//! The gain is used by the plan (its thrust scale, and the hover duty it starts a new plan
//! at) and by the SMDO-SMC's feedback (which divides by the gain it believes); the share of
//! the SMDO's estimate that the gain explains, `(k - 1) F[a_T]` through the SMDO's filter
//! `F`, is taken out of the disturbance both are given.

use crate::axes::Axes;
use crate::lti::{fourth_order_lowpass, second_order_lowpass, DiscreteLti, LtiError};
use nalgebra::SVector;
use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AdaptConfig {
    /// Estimate the thrust gain per axis (only with a plan: the plan and the SMDO-SMC use it).
    pub enabled: bool,
    /// The fit's memory (its forgetting time constant), s.
    pub memory_s: Axes<f64>,
    /// The ridge toward the model's gain, as a sum of squared thrust accelerations over ticks,
    /// (rad/s^2)^2: each tick adds the square of the filtered thrust acceleration to the fit,
    /// so against a memory of 10 s at 1 kHz a prior of 1 weighs as much as 10 000 ticks of a
    /// 0.01 rad/s^2 variation (tiny: the ridge decides only where the data cannot).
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

/// What the estimate needs of one tick, per axis, at the estimated state and the duty that
/// is applied over the coming interval (the one-tick delay: the last command).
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

/// One signal through the fit's filter ([`crate::lti::second_order_lowpass`], exact ZOH).
#[derive(Debug, Clone, Copy, PartialEq)]
struct Filtered {
    x: SVector<f64, 2>,
}

impl Filtered {
    /// At rest at `x`, as if it had been so for ever.
    fn at(x: f64) -> Self {
        Self {
            x: SVector::from([x, 0.0]),
        }
    }

    #[inline]
    fn step(&mut self, f: &DiscreteLti<2>, input: f64) -> f64 {
        f.step(&mut self.x, input);
        self.x[0]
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
    fit_filter: DiscreteLti<2>,
    miss: Axes<Filtered>,
    thrust: Axes<Filtered>,
    shape: Axes<Filtered>,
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
        let (a, b) = second_order_lowpass(1.0 / cfg.fit_filter_s);
        Ok(Self {
            smdo_filter: Axes::new(f(gamma_s.h)?, f(gamma_s.v)?),
            smdo_thrust: Axes::splat(SVector::zeros()),
            fit_filter: DiscreteLti::zoh(a, b, dt)?,
            miss: Axes::splat(Filtered::at(0.0)),
            thrust: Axes::splat(Filtered::at(0.0)),
            shape: Axes::splat(Filtered::at(0.0)),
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

    /// Forgets everything: the gain is the model's until the fit has settled again. The
    /// explained share starts at zero, as the SMDO's estimate does after its reset.
    pub fn reset(&mut self, x: &GainInputs) {
        self.smdo_thrust = Axes::splat(SVector::zeros());
        self.miss = Axes::splat(Filtered::at(0.0));
        self.thrust = x.thrust_accel.map(Filtered::at);
        self.shape = x.shape.map(Filtered::at);
        self.last = None;
        self.fit = Axes::splat(Fit::default());
        self.ticks = 0;
        self.gain = Axes::splat(1.0);
    }

    /// One tick. Non-finite inputs leave the fit as it is (and the next tick starts a new
    /// interval: a rate change over two ticks is no change over one).
    #[inline]
    pub fn step(&mut self, x: &GainInputs) {
        if !x.is_finite() {
            self.last = None;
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
        let (lo, hi, f) = (self.cfg.gain_min, self.cfg.gain_max, &self.fit_filter);
        let y = Axes::new(self.miss.h.step(f, miss.h), self.miss.v.step(f, miss.v));
        let a = Axes::new(
            self.thrust.h.step(f, last.thrust_accel.h),
            self.thrust.v.step(f, last.thrust_accel.v),
        );
        let c = Axes::new(
            self.shape.h.step(f, last.shape.h),
            self.shape.v.step(f, last.shape.v),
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
    /// The gains held in `lo..=hi` (max then min: no panic on a range the configuration's
    /// validation would have refused).
    fn map_gain(&self, lo: f64, hi: f64) -> Axes<f64> {
        let held = |f: &Fit| (1.0 + f.gain_error()).max(lo).min(hi);
        Axes::new(held(&self.h), held(&self.v))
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
}
