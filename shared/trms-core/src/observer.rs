//! The observer: everything the controller needs that the rig does not measure.
//!
//! - angle rates from Levant differentiators on the (quantized) encoder angles;
//! - the filtered rotor inputs `x3`, propagated from the applied duty through their known
//!   first-order lags (exact discretisation);
//! - the sliding mode disturbance observer (paper eq. 18-28) in its velocity form:
//!   substituting `sigma` and `xi` gives `s(t) = x2(0) - x2(t) + int (f1 + g1 delta1 - v)`, so the
//!   SMDO needs no reference and can run here, one process upstream of the controller, fed
//!   with `delta1` of the previous command. `v = K1 sgn(s)`, and `v_eq_hat = LPF(v)` through
//!   `1/(gamma s + 1)^4`, discretised exactly.

use crate::axes::Axes;
use crate::eso::Eso;
use crate::levant::sgn;
use crate::levant::{Differentiator, DifferentiatorOrder};
use crate::lti::{fourth_order_lowpass, DiscreteLti, LtiError};
use crate::model::{Model, PlantInputs, RateState};
use crate::plant::Measurement;
use nalgebra::SVector;
use serde::{Deserialize, Serialize};

/// How the angle rates are estimated.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum RateEstimator {
    /// Levant differentiators on the encoder angles (the paper's choice).
    #[default]
    Levant,
    /// A linear observer of angle, rate and unmodelled acceleration driven by the model's
    /// acceleration ([`crate::eso`]): the angle estimate is smoothed below one count too.
    ModelObserver,
}

/// What drives the SMDO's integral in place of the thrust.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum SmdoInput {
    /// The paper's form: the controller's virtual control `delta1` of the previous command.
    /// While the input saturates, `delta1 - rho1` leaks into the estimate (clip `delta1`).
    Delta1,
    /// The thrust estimate `rho1(x3_hat)`: the estimate is then of the disturbance alone.
    /// The default: measured better on this rig (see the README).
    #[default]
    Thrust,
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ObserverConfig {
    /// Levant differentiators or the model-based observer.
    pub rate_estimator: RateEstimator,
    /// Bandwidth of the model-based observer per axis, rad/s.
    pub rate_observer_bandwidth_rad_s: Axes<f64>,
    /// Its bandwidth for the first `rate_observer_start_s` after each (re)start, rad/s: what
    /// the model misses is unknown then, and largest on a rig it gets wrong ([`crate::eso`]).
    pub rate_observer_start_bandwidth_rad_s: Axes<f64>,
    /// How long the start bandwidth holds, s, rounded to whole ticks (0: none).
    pub rate_observer_start_s: f64,
    /// Order of the Levant differentiators that estimate the angle rates.
    pub rate_differentiator: DifferentiatorOrder,
    /// Their Lipschitz constant `L` per axis (bound on the highest derivative the order needs).
    pub rate_lipschitz: Axes<f64>,
    /// SMDO injection gain `K1` per axis, rad/s^2; must exceed the disturbance bound.
    pub smdo_k1: Axes<f64>,
    /// SMDO filter time constant `gamma` per axis, s.
    pub smdo_gamma_s: Axes<f64>,
    pub smdo_input: SmdoInput,
    /// Feed the model's angular acceleration `f1 + g1 rho1(x3_hat)` into the rate
    /// differentiators, which then only follow the unmodelled rest (`rate_lipschitz` bounds
    /// that rest): far less noise from quantized angles than differentiating blind.
    pub rate_model_feedforward: bool,
    /// Model the rotor reaction terms of eq. 7 (known from the rotor state and the applied
    /// duty) instead of leaving them in `d` for the SMDO, as the paper's eq. 12 does.
    pub model_rotor_reaction: bool,
}

impl Default for ObserverConfig {
    fn default() -> Self {
        Self {
            rate_estimator: RateEstimator::ModelObserver,
            // 4 rad/s, 8 for the first 3 s (was 3 throughout): on truths the model gets
            // wrong the slower observer reported a fall for a second while a tail-heavy beam
            // rose from the start, and the plan and the law drove it past the stops (`trms
            // robust`, docs/control.md); the nominal tables and the chattering margins are
            // within their targets either way, and a faster steady observer (5 and up) left
            // stabilize-loe's recovery marginal (5.7-5.9 s instead of 2.8 s).
            rate_observer_bandwidth_rad_s: Axes::splat(4.0),
            rate_observer_start_bandwidth_rad_s: Axes::splat(8.0),
            rate_observer_start_s: 3.0,
            rate_differentiator: DifferentiatorOrder::Second,
            rate_lipschitz: Axes::new(2.79, 9.06),
            // Pitch 6 (the paper's tuning: 2.73): with the model nominal, a truth that rests
            // level with the main rotor reversed differs from it by more than 2.73 rad/s^2,
            // and the SMDO, whose estimate cannot exceed K1, left the plan predicting a fall
            // that did not come (`trms robust`, docs/control.md).
            smdo_k1: Axes::new(0.69, 6.0),
            smdo_gamma_s: Axes::new(1.91, 0.15),
            smdo_input: SmdoInput::Thrust,
            rate_model_feedforward: false,
            model_rotor_reaction: true,
        }
    }
}

impl ObserverConfig {
    /// The paper's observer: Levant differentiators on the encoder angles, the rotor reactions
    /// left in `d` for the SMDO (gains as tuned for the paper's law).
    /// Every key the Levant law uses is pinned here; only the model-based observer's own
    /// (unused by it) follow the default, so that a default that moves cannot move it.
    pub fn paper() -> Self {
        Self {
            rate_estimator: RateEstimator::Levant,
            rate_differentiator: DifferentiatorOrder::Second,
            rate_lipschitz: Axes::new(2.79, 9.06),
            smdo_k1: Axes::new(0.69, 2.73),
            smdo_gamma_s: Axes::new(1.91, 0.633),
            smdo_input: SmdoInput::Thrust,
            rate_model_feedforward: false,
            model_rotor_reaction: false,
            ..Self::default()
        }
    }
}

/// The observer's output for one tick: the controller's whole view of the plant.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Estimate {
    /// x1_hat: angles, rad.
    pub angle: Axes<f64>,
    /// x2_hat: rates, rad/s.
    pub rate: Axes<f64>,
    /// x3_hat: filtered rotor inputs, duty.
    pub rotor: Axes<f64>,
    /// `v_eq_hat`, the SMDO's estimate of `-d`, rad/s^2.
    pub disturbance: Axes<f64>,
    /// The SMDO's auxiliary sliding variable `s`, rad/s.
    pub smdo_s: Axes<f64>,
    /// Modelled rotor reaction accelerations (zero unless `model_rotor_reaction`), rad/s^2;
    /// the controller treats them as part of `f1`.
    pub reaction: Axes<f64>,
}

/// The SMDO on its own (velocity form), so it can be tested against the paper's form.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Smdo {
    k1: Axes<f64>,
    dt: f64,
    filter: Axes<DiscreteLti<4>>,
    w: Axes<SVector<f64, 4>>,
    x2_0: Axes<f64>,
    integral: Axes<f64>,
    /// `f1 + g1 * input - v` is integrated by the left rectangle rule: the terms of the
    /// previous tick, completed with the input that tick's command chose.
    prev_f1: Axes<f64>,
    prev_g1: Axes<f64>,
    prev_v: Axes<f64>,
}

impl Smdo {
    pub fn new(k1: Axes<f64>, gamma_s: Axes<f64>, dt: f64) -> Result<Self, LtiError> {
        let f = |g: f64| {
            let (a, b) = fourth_order_lowpass(g);
            DiscreteLti::zoh(a, b, dt)
        };
        Ok(Self {
            k1,
            dt,
            filter: Axes::new(f(gamma_s.h)?, f(gamma_s.v)?),
            w: Axes::splat(SVector::zeros()),
            x2_0: Axes::splat(0.0),
            integral: Axes::splat(0.0),
            prev_f1: Axes::splat(0.0),
            prev_g1: Axes::splat(0.0),
            prev_v: Axes::splat(0.0),
        })
    }

    /// Starts at `s = 0` (as the integral surface makes it) with the filter at `initial_estimate`.
    pub fn reset(
        &mut self,
        x2: Axes<f64>,
        f1: Axes<f64>,
        g1: Axes<f64>,
        initial_estimate: Axes<f64>,
    ) {
        self.x2_0 = x2;
        self.integral = Axes::splat(0.0);
        self.prev_f1 = f1;
        self.prev_g1 = g1;
        self.prev_v = Axes::splat(0.0);
        self.w = initial_estimate.map(|e| SVector::from([e, 0.0, 0.0, 0.0]));
    }

    /// One tick. `prev_input` is what multiplied `g1` over the last interval (delta1 of the
    /// previous command, or the thrust estimate). Returns `(s, v_eq_hat)`.
    #[inline]
    pub fn step(
        &mut self,
        x2: Axes<f64>,
        f1: Axes<f64>,
        g1: Axes<f64>,
        prev_input: Axes<f64>,
    ) -> (Axes<f64>, Axes<f64>) {
        self.integral =
            self.integral + (self.prev_f1 + self.prev_g1 * prev_input - self.prev_v) * self.dt;
        let s = self.x2_0 - x2 + self.integral;
        let v = self.k1.zip(s, |k, s| k * sgn(s));
        self.filter.h.step(&mut self.w.h, v.h);
        self.filter.v.step(&mut self.w.v, v.v);
        self.prev_f1 = f1;
        self.prev_g1 = g1;
        self.prev_v = v;
        (s, Axes::new(self.w.h[0], self.w.v[0]))
    }
}

/// The rate estimators of both axes.
#[derive(Debug, Clone)]
enum Rates {
    Levant(Axes<Differentiator>),
    Model(Axes<Eso>),
}

/// The observer of one loop.
#[derive(Debug, Clone)]
pub struct Observer {
    model: Model,
    cfg: ObserverConfig,
    rates: Rates,
    /// exp(-T / T_rotor): exact ZOH decay of the rotor lags over one tick.
    rotor_decay: Axes<f64>,
    rotor: Axes<f64>,
    prev_duty: Axes<f64>,
    prev_thrust: Axes<f64>,
    /// Model acceleration at the last tick, fed to the differentiators (zero when disabled).
    prev_accel: Axes<f64>,
    smdo: Smdo,
    initialized: bool,
    /// The gap [`Observer::restart_after_gap`] carries the rotor states across, for the
    /// first tick after it.
    gap: Option<Gap>,
}

/// Where the rotors were when the measurements stopped: their states and the duty applied at
/// the last tick before the gap, and how many ticks it lasted.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Gap {
    rotor: Axes<f64>,
    duty: Axes<f64>,
    missed: u64,
}

impl Gap {
    /// The rotor states at the first tick after the gap, whose applied duty is `after`: the
    /// exact lag (`decay` per tick) through the duty applied before the gap, then a straight
    /// line to `after`, which is the safe state's ramp the plant applied in the meantime.
    fn across(&self, after: Axes<f64>, decay: Axes<f64>) -> Axes<f64> {
        // Inputs u_j = d0 + s j over the intervals j = 0..n, s = (d1 - d0) / n:
        // x_n = a^n x0 + d0 (1 - a^n) + s (1 - a) ((n - 1) S0 - S1), with S0 = sum a^m and
        // S1 = sum m a^m over m = 0..n-1.
        let n = self.missed as f64 + 1.0;
        let one = |x0: f64, d0: f64, d1: f64, a: f64| {
            let an = a.powf(n);
            let s0 = (1.0 - an) / (1.0 - a);
            let s1 = a * (1.0 - n * a.powf(n - 1.0) + (n - 1.0) * an) / ((1.0 - a) * (1.0 - a));
            let s = (d1 - d0) / n;
            an * x0 + d0 * (1.0 - an) + s * (1.0 - a) * ((n - 1.0) * s0 - s1)
        };
        Axes::new(
            one(self.rotor.h, self.duty.h, after.h, decay.h),
            one(self.rotor.v, self.duty.v, after.v, decay.v),
        )
    }
}

impl Observer {
    pub fn new(model: Model, cfg: ObserverConfig, dt: f64) -> Result<Self, LtiError> {
        let d = |l: f64| Differentiator::new(cfg.rate_differentiator, l, dt);
        let start_ticks = (cfg.rate_observer_start_s / dt).round() as u64;
        let e = |w: f64, start: f64| Eso::new(w, dt).with_start(start, start_ticks);
        let rates = match cfg.rate_estimator {
            RateEstimator::Levant => {
                Rates::Levant(Axes::new(d(cfg.rate_lipschitz.h), d(cfg.rate_lipschitz.v)))
            }
            RateEstimator::ModelObserver => Rates::Model(Axes::new(
                e(
                    cfg.rate_observer_bandwidth_rad_s.h,
                    cfg.rate_observer_start_bandwidth_rad_s.h,
                ),
                e(
                    cfg.rate_observer_bandwidth_rad_s.v,
                    cfg.rate_observer_start_bandwidth_rad_s.v,
                ),
            )),
        };
        Ok(Self {
            rates,
            rotor_decay: model.rotor_time_constant().map(|tc| (-dt / tc).exp()),
            smdo: Smdo::new(cfg.smdo_k1, cfg.smdo_gamma_s, dt)?,
            model,
            cfg,
            rotor: Axes::splat(0.0),
            prev_duty: Axes::splat(0.0),
            prev_thrust: Axes::splat(0.0),
            prev_accel: Axes::splat(0.0),
            initialized: false,
            gap: None,
        })
    }

    /// Initialises from a measurement (bumpless start or restart): differentiators at the
    /// measured angles with zero rate, rotor states at the duty now applied (its steady
    /// state) or as carried across a gap, the SMDO at `s = 0` with a zero disturbance
    /// estimate.
    pub fn reset(&mut self, m: &Measurement) {
        let rate = if m.rate.is_finite() {
            m.rate
        } else {
            Axes::splat(0.0)
        };
        self.rotor = self.gap.take().map_or(m.applied_duty, |g| {
            g.across(m.applied_duty, self.rotor_decay)
        });
        self.prev_duty = m.applied_duty;
        self.prev_thrust = self.model.thrust(self.rotor);
        let f1 = self.model.f1(m.angle, rate, self.rotor);
        let g1 = self.model.g1(m.angle.v);
        self.prev_accel = if self.cfg.rate_model_feedforward {
            f1 + g1 * self.prev_thrust
        } else {
            Axes::splat(0.0)
        };
        let accel = self.model_acceleration(m.angle, rate, m.applied_duty);
        match &mut self.rates {
            Rates::Levant(d) => {
                d.h.reset(m.angle.h, rate.h);
                d.v.reset(m.angle.v, rate.v);
            }
            Rates::Model(o) => {
                o.h.reset(m.angle.h, rate.h);
                o.v.reset(m.angle.v, rate.v);
                o.h.predict(accel.h);
                o.v.predict(accel.v);
            }
        }
        self.smdo.reset(rate, f1, g1, Axes::splat(0.0));
        self.initialized = true;
    }

    /// The whole model's angular acceleration over the coming tick (the rotor reactions of
    /// the applied duty included): what drives the model-based observer.
    #[inline]
    fn model_acceleration(&self, angle: Axes<f64>, rate: Axes<f64>, duty: Axes<f64>) -> Axes<f64> {
        self.model.angular_acceleration(
            &RateState {
                angle,
                rate,
                rotor: self.rotor,
            },
            &PlantInputs {
                duty,
                thrust_scale: Axes::splat(1.0),
                load_torque: Axes::splat(0.0),
                pitch_load_per_cos: 0.0,
            },
        )
    }

    /// Forgets the state: the next step initialises from its measurement, as a new process
    /// does.
    pub fn restart(&mut self) {
        self.initialized = false;
        self.gap = None;
    }

    /// After a gap of `missed` ticks without a measurement (the plant restarted, its sensor
    /// failed, this observer was stopped): forgets the state as [`Observer::restart`] does,
    /// except the rotor states, which are carried across the gap. Whatever the gap's cause,
    /// the plant was in its safe state through it (no measurement, or no estimate and so no
    /// command), ramping the duty down from the one before the gap to the one after it; the
    /// rotors follow that ramp only through their lag. Restarted at the duty applied after
    /// the gap, the rotor states said the main rotor had slowed when, 0.3 s into a 1.43 s lag,
    /// it still had 80 % of its input; the plan then started from a falling beam and drove it
    /// 0.5 rad down (a soak's sensor-read faults: 12 s to settle). A restarted plant's gap
    /// (its rig's watchdog cut the rotors at once) is taken as the same ramp, which
    /// overstates the main rotor by about 0.015-0.02 after a 50-70 ms restart.
    pub fn restart_after_gap(&mut self, missed: u64) {
        if self.initialized {
            self.gap = Some(Gap {
                rotor: self.rotor,
                duty: self.prev_duty,
                missed,
            });
        }
        self.initialized = false;
    }

    /// The angle and rate estimates alone, so a service can time them: the measured angles
    /// and Levant differentiators' rates, or the model-based observer's correction.
    #[inline]
    pub fn estimate_rates(&mut self, m: &Measurement) -> (Axes<f64>, Axes<f64>) {
        let (angle, rate) = match &mut self.rates {
            Rates::Levant(d) => {
                let a = self.prev_accel;
                let r = Axes::new(
                    d.h.step_with_input(m.angle.h, a.h),
                    d.v.step_with_input(m.angle.v, a.v),
                );
                (m.angle, r)
            }
            Rates::Model(o) => {
                let (ah, rh) = o.h.correct(m.angle.h);
                let (av, rv) = o.v.correct(m.angle.v);
                (Axes::new(ah, av), Axes::new(rh, rv))
            }
        };
        if m.rate.is_finite() {
            (m.angle, m.rate)
        } else {
            (angle, rate)
        }
    }

    /// One tick: measurement k and the `delta1` of command k-1 (`None` before the first command).
    pub fn step(&mut self, m: &Measurement, prev_delta1: Option<Axes<f64>>) -> Estimate {
        self.step_timed(m, prev_delta1, || 0).0
    }

    /// [`Observer::step`], also returning how long the rate differentiators took as measured
    /// by the caller's clock `now` (ns). The core has no clock of its own; a service passes
    /// the monotonic clock, the simulator nothing.
    pub fn step_timed(
        &mut self,
        m: &Measurement,
        prev_delta1: Option<Axes<f64>>,
        now: impl Fn() -> u64,
    ) -> (Estimate, u64) {
        if !self.initialized {
            self.reset(m);
            let e = Estimate {
                angle: m.angle,
                rate: if m.rate.is_finite() {
                    m.rate
                } else {
                    Axes::splat(0.0)
                },
                rotor: self.rotor,
                disturbance: Axes::splat(0.0),
                smdo_s: Axes::splat(0.0),
                reaction: Axes::splat(0.0),
            };
            return (e, 0);
        }
        let t0 = now();
        let (angle, rate) = self.estimate_rates(m);
        let levant_ns = now().saturating_sub(t0);
        // The duty applied over [t_{k-1}, t_k) was reported with measurement k-1.
        self.rotor = self.rotor.zip(self.rotor_decay, |x, a| a * x)
            + (Axes::splat(1.0) - self.rotor_decay) * self.prev_duty;
        self.prev_duty = m.applied_duty;
        // The model once at this state: the SMDO's terms, and the whole acceleration for the
        // rate observer.
        let terms = self.model.acceleration_terms(
            &RateState {
                angle,
                rate,
                rotor: self.rotor,
            },
            m.applied_duty,
        );
        let reaction = if self.cfg.model_rotor_reaction {
            terms.reaction
        } else {
            Axes::splat(0.0)
        };
        let f1 = terms.f1 + reaction;
        let g1 = terms.g1;
        let input = match (self.cfg.smdo_input, prev_delta1) {
            (SmdoInput::Delta1, Some(d)) if d.is_finite() => d,
            _ => self.prev_thrust,
        };
        let (s, disturbance) = self.smdo.step(rate, f1, g1, input);
        self.prev_thrust = terms.thrust;
        if self.cfg.rate_model_feedforward {
            self.prev_accel = f1 + g1 * self.prev_thrust;
        }
        if let Rates::Model(o) = &mut self.rates {
            let a = terms.total(Axes::splat(1.0), Axes::splat(0.0));
            o.h.predict(a.h);
            o.v.predict(a.v);
        }
        let e = Estimate {
            angle,
            rate,
            rotor: self.rotor,
            disturbance,
            smdo_s: s,
            reaction,
        };
        (e, levant_ns)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The identity of spec section 2: the paper's form `s = sigma + xi`, with `sigma` the
    /// integral sliding surface and `xi` integrated per eq. 21, equals the velocity form
    /// `x2(0) - x2 + int (f1 + g1 delta1 - v)` that the observer uses. Both are integrated
    /// here by the same left rectangle rule on the same smooth signals; the two differ only by
    /// the discretisation of `int e' = e - e(0)`, which is O(T).
    #[test]
    fn smdo_identity_holds_numerically() {
        let dt = 1e-4;
        let lam = Axes::new(2.0, 3.0);
        let mut smdo = Smdo::new(Axes::new(1.0, 2.0), Axes::splat(0.05), dt).unwrap();
        // Smooth made-up signals standing in for the loop's.
        let x1 = |t: f64| Axes::new(0.3 * (1.3 * t).sin(), -0.2 + 0.1 * (0.7 * t).cos());
        let x2 = |t: f64| Axes::new(0.39 * (1.3 * t).cos(), -0.07 * (0.7 * t).sin());
        let xd = |t: f64| Axes::new(0.5 * (0.9 * t).sin(), 0.1 * t.sin());
        let xd1 = |t: f64| Axes::new(0.45 * (0.9 * t).cos(), 0.1 * t.cos());
        let xd2 = |t: f64| Axes::new(-0.405 * (0.9 * t).sin(), -0.1 * t.sin());
        let f1 = |t: f64| Axes::new(0.2 * t.cos(), -0.5 + 0.1 * t);
        let g1 = |_t: f64| Axes::new(4.0, 4.3);
        let delta1 = |t: f64| Axes::new(0.05 * t.sin(), 0.6 + 0.01 * t);
        smdo.reset(x2(0.0), f1(0.0), g1(0.0), Axes::splat(0.0));
        let e = |t: f64| xd(t) - x1(t);
        let ed = |t: f64| xd1(t) - x2(t);
        let (e0, ed0) = (e(0.0), ed(0.0));
        let mut int_e = Axes::splat(0.0);
        let mut xi = Axes::splat(0.0);
        let mut prev_v = Axes::splat(0.0);
        let mut worst: f64 = 0.0;
        for k in 1..=50_000 {
            let (tp, t) = ((k - 1) as f64 * dt, k as f64 * dt);
            int_e = int_e + e(tp) * dt;
            xi = xi
                + (-xd2(tp) - lam * ed(tp) * 2.0 - lam * lam * e(tp)
                    + f1(tp)
                    + g1(tp) * delta1(tp)
                    - prev_v)
                    * dt;
            let sigma = ed(t) + lam * e(t) * 2.0 + lam * lam * int_e - ed0 - lam * e0 * 2.0;
            let (s, _) = smdo.step(x2(t), f1(t), g1(t), delta1(tp));
            prev_v = s.zip(Axes::new(1.0, 2.0), |s, k| k * sgn(s));
            // The observer's v at this tick came from its own s; the paper's form must agree.
            let paper_s = sigma + xi;
            worst = worst
                .max((paper_s.h - s.h).abs())
                .max((paper_s.v - s.v).abs());
        }
        assert!(
            worst < 5e-3,
            "velocity form and paper form differ by {worst}"
        );
    }

    /// With a constant disturbance d, `v_eq_hat` converges to `-d`.
    #[test]
    fn smdo_estimates_a_constant_disturbance() {
        let dt = 1e-3;
        let mut smdo = Smdo::new(Axes::splat(2.0), Axes::splat(0.05), dt).unwrap();
        let d = Axes::new(0.7, -0.4);
        let (f1, g1, thrust) = (
            Axes::new(0.1, -1.0),
            Axes::new(4.0, 4.3),
            Axes::new(0.0, 0.3),
        );
        // Simulate x2' = f1 + g1 thrust + d exactly (constant terms).
        let mut x2 = Axes::splat(0.0);
        smdo.reset(x2, f1, g1, Axes::splat(0.0));
        let mut est = Axes::splat(0.0);
        for _ in 0..5000 {
            x2 = x2 + (f1 + g1 * thrust + d) * dt;
            est = smdo.step(x2, f1, g1, thrust).1;
        }
        assert!(
            (est.h + d.h).abs() < 0.02 && (est.v + d.v).abs() < 0.02,
            "{est:?}"
        );
    }

    #[test]
    fn rotor_propagation_is_exact_first_order_lag() {
        let model = Model::default();
        let mut obs = Observer::new(model, ObserverConfig::default(), 1e-3).unwrap();
        let mut m = Measurement::default();
        obs.step(&m, None);
        m.applied_duty = Axes::new(0.5, 0.8);
        obs.step(&m, None);
        let mut last = Estimate::default();
        for _ in 0..1000 {
            last = obs.step(&m, None);
        }
        // After 1 s the lag has gone 1 - exp(-1/T) of the way.
        let want = Axes::new(
            0.5 * (1.0 - (-1.0 / model.p.t_tr).exp()),
            0.8 * (1.0 - (-1.0 / model.p.t_mr).exp()),
        );
        assert!((last.rotor.h - want.h).abs() < 1e-12 && (last.rotor.v - want.v).abs() < 1e-12);
    }

    /// Across a gap the rotors follow the safe state's ramp from the duty before it to the
    /// duty after it through their lag: the same states as stepping through the gap with that
    /// ramp. A new start has nothing to carry and takes the duty applied now.
    #[test]
    fn a_gap_carries_the_rotor_states_through_their_lag() {
        let model = Model::default();
        let new = || Observer::new(model, ObserverConfig::default(), 1e-3).unwrap();
        let duty = |h: f64, v: f64| Measurement {
            applied_duty: Axes::new(h, v),
            ..Measurement::default()
        };
        let hover = duty(0.1, 0.8);
        let (mut through, mut gapped) = (new(), new());
        for _ in 0..5000 {
            through.step(&hover, None);
            gapped.step(&hover, None);
        }
        // 300 ticks without a measurement; the plant ramped 0.8 down to 0.65 (0.5 duty/s).
        let ramp = |j: f64| duty(0.1 - 0.1 * j / 301.0, 0.8 - 0.15 * j / 301.0);
        let mut want = Estimate::default();
        for j in 1..=301 {
            want = through.step(&ramp(j as f64), None);
        }
        gapped.restart_after_gap(300);
        let after = ramp(301.0);
        let got = gapped.step(&after, None);
        assert!(
            (got.rotor.v - want.rotor.v).abs() < 1e-9,
            "{got:?} vs {want:?}"
        );
        assert!(
            (got.rotor.h - want.rotor.h).abs() < 1e-9,
            "{got:?} vs {want:?}"
        );
        assert!(
            got.rotor.v > after.applied_duty.v + 0.02,
            "lagging the ramp: {got:?}"
        );
        // No tick missed: one interval of the duty before, as a step would.
        let (mut through, mut gapped) = (new(), new());
        for _ in 0..5000 {
            through.step(&hover, None);
            gapped.step(&hover, None);
        }
        let off = Measurement::default();
        let want = through.step(&off, None);
        gapped.restart_after_gap(0);
        let got = gapped.step(&off, None);
        assert!(
            (got.rotor - want.rotor).map(f64::abs).v < 1e-12,
            "{got:?} vs {want:?}"
        );
        // Restarted as a new process: the duty applied now.
        let mut fresh = new();
        fresh.step(&hover, None);
        fresh.restart();
        assert_eq!(fresh.step(&off, None).rotor, Axes::splat(0.0));
    }
}
