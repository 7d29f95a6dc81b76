//! The simulated rig: the momentum-form model integrated by fixed-step RK4 under a
//! zero-order-hold input, with scheduled faults and an encoder/noise sensor model.
//!
//! This is the same code whether the loop runs in-process (`trms sim`) or the plant runs as its
//! own service; a hardware backend replaces it behind the service's I/O trait.

use crate::axes::Axes;
use crate::model::{Model, MomentumState, PlantInputs, RateState};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use serde::{Deserialize, Serialize};

/// One classical RK4 step of `x' = f(x)` over `h`.
#[inline]
pub fn rk4_step<const N: usize>(
    f: impl Fn(&[f64; N]) -> [f64; N],
    x: &[f64; N],
    h: f64,
) -> [f64; N] {
    let add = |a: &[f64; N], b: &[f64; N], s: f64| {
        let mut r = *a;
        for i in 0..N {
            r[i] += s * b[i];
        }
        r
    };
    let k1 = f(x);
    let k2 = f(&add(x, &k1, h / 2.0));
    let k3 = f(&add(x, &k2, h / 2.0));
    let k4 = f(&add(x, &k3, h));
    let mut r = *x;
    for i in 0..N {
        r[i] += h / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i]);
    }
    r
}

/// Loss of effectiveness of one rotor: its thrust is multiplied by `1 - loss` while active.
/// The rotor speed (and so the gyroscopic term) is unchanged, as the spec prescribes.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ThrustLoss {
    /// Fraction of thrust lost, in [0, 1].
    pub loss: f64,
    pub start_s: f64,
    /// The loss ends here (the rotor recovers); `None`: lasts to the end of the run.
    #[serde(default)]
    pub end_s: Option<f64>,
}

/// A constant external torque on one axis, added to `dH/dt` while active.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LoadTorque {
    /// N m; on pitch, positive is nose-up.
    pub torque_nm: f64,
    pub start_s: f64,
    #[serde(default)]
    pub end_s: Option<f64>,
}

fn active(t: f64, start: f64, end: Option<f64>) -> bool {
    t >= start && end.is_none_or(|e| t < e)
}

/// Faults scheduled in a run. Each is optional.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Faults {
    pub main_thrust_loss: Option<ThrustLoss>,
    pub tail_thrust_loss: Option<ThrustLoss>,
    pub pitch_load: Option<LoadTorque>,
    pub yaw_load: Option<LoadTorque>,
}

impl Faults {
    /// Thrust scale and load torque in force at time `t`.
    pub fn at(&self, t: f64) -> (Axes<f64>, Axes<f64>) {
        let scale = |l: &Option<ThrustLoss>| match l {
            Some(l) if active(t, l.start_s, l.end_s) => 1.0 - l.loss,
            _ => 1.0,
        };
        let load = |l: &Option<LoadTorque>| match l {
            Some(l) if active(t, l.start_s, l.end_s) => l.torque_nm,
            _ => 0.0,
        };
        (
            Axes::new(scale(&self.tail_thrust_loss), scale(&self.main_thrust_loss)),
            Axes::new(load(&self.yaw_load), load(&self.pitch_load)),
        )
    }

    /// Overlays `other`'s faults on these: any fault `other` sets replaces this one's.
    pub fn overlay(&self, other: &Faults) -> Faults {
        Faults {
            main_thrust_loss: other.main_thrust_loss.or(self.main_thrust_loss),
            tail_thrust_loss: other.tail_thrust_loss.or(self.tail_thrust_loss),
            pitch_load: other.pitch_load.or(self.pitch_load),
            yaw_load: other.yaw_load.or(self.yaw_load),
        }
    }
}

/// What the sensors measure.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SensorConfig {
    /// Encoder pulses per revolution (4096 on the Feedback rig); at least 1 (an unquantized
    /// measurement is `ideal`).
    pub encoder_ppr: u32,
    /// Standard deviation of additive Gaussian angle noise, rad (before quantization).
    pub noise_std_rad: f64,
    /// Seed of the noise generator: the same seed gives the same run.
    pub seed: u64,
    /// Ideal measurement: the true angles (no quantization, no noise) and the true rates,
    /// which the observer then uses instead of estimating them. For comparison only; a real
    /// rig measures quantized angles alone.
    #[serde(alias = "ideal_rates")]
    pub ideal: bool,
}

impl Default for SensorConfig {
    fn default() -> Self {
        Self {
            encoder_ppr: 4096,
            noise_std_rad: 0.0,
            seed: 1,
            ideal: false,
        }
    }
}

/// One sample of what the plant reports at tick k.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Measurement {
    /// Measured angles (quantized, noisy), rad.
    pub angle: Axes<f64>,
    /// Measured rates, rad/s; NaN unless the sensor reports them (ideal mode).
    pub rate: Axes<f64>,
    /// Duty that the plant applies over `[t_k, t_k+1)`: the command of tick k-1 as accepted.
    pub applied_duty: Axes<f64>,
}

/// The sensor model, with its own seeded generator so runs are reproducible.
#[derive(Debug, Clone)]
pub struct Sensor {
    cfg: SensorConfig,
    quantum: f64,
    rng: ChaCha8Rng,
    noise: Option<Normal<f64>>,
}

impl Sensor {
    pub fn new(cfg: SensorConfig) -> Self {
        let quantum = if cfg.ideal || cfg.encoder_ppr == 0 {
            0.0
        } else {
            2.0 * std::f64::consts::PI / f64::from(cfg.encoder_ppr)
        };
        let noise = (!cfg.ideal && cfg.noise_std_rad > 0.0)
            .then(|| Normal::new(0.0, cfg.noise_std_rad).expect("validated std"));
        Self {
            cfg,
            quantum,
            rng: ChaCha8Rng::seed_from_u64(cfg.seed),
            noise,
        }
    }

    /// Encoder reading: angle rounded to the nearest count.
    #[inline]
    pub fn quantize(&self, angle: f64) -> f64 {
        if self.quantum > 0.0 {
            (angle / self.quantum).round() * self.quantum
        } else {
            angle
        }
    }

    pub fn measure(&mut self, truth: &RateState, applied_duty: Axes<f64>) -> Measurement {
        let mut angle = truth.angle;
        if let Some(n) = self.noise {
            angle.h += n.sample(&mut self.rng);
            angle.v += n.sample(&mut self.rng);
        }
        Measurement {
            angle: angle.map(|a| self.quantize(a)),
            rate: if self.cfg.ideal {
                truth.rate
            } else {
                Axes::splat(f64::NAN)
            },
            applied_duty,
        }
    }
}

/// The simulated plant.
#[derive(Debug, Clone)]
pub struct Plant {
    model: Model,
    x: [f64; 6],
    t: f64,
    max_substep_s: f64,
    faults: Faults,
}

impl Plant {
    /// `max_substep_s` is the longest RK4 step; a control period is split evenly to respect it.
    pub fn new(model: Model, x0: &RateState, faults: Faults, max_substep_s: f64) -> Self {
        Self {
            x: model.momentum_state(x0).to_array(),
            model,
            t: 0.0,
            max_substep_s,
            faults,
        }
    }

    pub fn model(&self) -> &Model {
        &self.model
    }
    pub fn time_s(&self) -> f64 {
        self.t
    }
    pub fn state(&self) -> RateState {
        self.model.rate_state(&MomentumState::from_array(&self.x))
    }
    pub fn momentum_state(&self) -> MomentumState {
        MomentumState::from_array(&self.x)
    }

    /// Holds `duty` (clamped to [-1, 1], where the fitted polynomials are valid) for
    /// `duration_s`, with as many equal RK4 sub-steps as `max_substep_s` requires.
    pub fn advance(&mut self, duty: Axes<f64>, duration_s: f64) {
        let duty = duty.map(|u| {
            if u.is_finite() {
                u.clamp(-1.0, 1.0)
            } else {
                0.0
            }
        });
        let n = ((duration_s / self.max_substep_s) - 1e-9).ceil().max(1.0) as usize;
        let h = duration_s / n as f64;
        for _ in 0..n {
            // Faults are sampled at the start of each sub-step: a fault time falls on a
            // sub-step boundary when it is a multiple of the sub-step.
            let (thrust_scale, load_torque) = self.faults.at(self.t + 1e-12);
            let inp = PlantInputs {
                duty,
                thrust_scale,
                load_torque,
                pitch_load_per_cos: 0.0,
            };
            self.x = rk4_step(|x| self.model.derivative(x, &inp), &self.x, h);
            self.t += h;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// RK4 is fourth order: halving the step divides the error by about 16.
    #[test]
    fn rk4_convergence_order_on_the_plant() {
        let model = Model::default();
        let x0 = RateState {
            angle: Axes::new(0.0, -0.5),
            rate: Axes::new(0.2, 0.0),
            rotor: Axes::new(0.1, 0.3),
        };
        let run = |h: f64| {
            let mut p = Plant::new(model, &x0, Faults::default(), h);
            for _ in 0..20 {
                p.advance(Axes::new(0.4, 0.9), 0.1);
            }
            p.momentum_state().to_array()
        };
        let reference = run(0.1 / 256.0);
        let err = |h: f64| {
            let x = run(h);
            x.iter()
                .zip(&reference)
                .map(|(a, b)| (a - b).abs())
                .fold(0.0, f64::max)
        };
        let (e1, e2, e3) = (err(0.1 / 4.0), err(0.1 / 8.0), err(0.1 / 16.0));
        let (r1, r2) = ((e1 / e2).log2(), (e2 / e3).log2());
        assert!(
            r1 > 3.5 && r2 > 3.5,
            "observed orders {r1:.2}, {r2:.2} (errors {e1:e} {e2:e} {e3:e})"
        );
    }

    /// The default of one RK4 step per 1 ms control period: over 20 s of full-authority duty
    /// swings (bang-bang on both rotors, the pitch swinging over more than 0.9 rad) its angles stay
    /// within 1e-5 of an encoder count (2 pi / 4096; measured 2.9e-9 rad, 2e-6 counts) of a 1/32 ms reference, so a
    /// finer truth would change no measurement.
    #[test]
    fn one_step_per_millisecond_is_far_below_an_encoder_count() {
        let model = Model::default();
        let x0 = RateState {
            angle: Axes::new(0.0, -0.5),
            ..Default::default()
        };
        let duty = |k: usize| {
            let s = |period: usize| {
                if (k / period).is_multiple_of(2) {
                    1.0
                } else {
                    -1.0
                }
            };
            Axes::new(0.9 * s(1700), s(3100))
        };
        let mut coarse = Plant::new(model, &x0, Faults::default(), 1e-3);
        let mut fine = Plant::new(model, &x0, Faults::default(), 1e-3 / 32.0);
        let mut worst = 0.0f64;
        let (mut lo, mut hi) = (0.0f64, 0.0f64);
        for k in 0..20_000 {
            coarse.advance(duty(k), 1e-3);
            fine.advance(duty(k), 1e-3);
            let (c, f) = (coarse.state().angle, fine.state().angle);
            worst = worst.max((c.h - f.h).abs()).max((c.v - f.v).abs());
            (lo, hi) = (lo.min(f.v), hi.max(f.v));
        }
        let count = 2.0 * std::f64::consts::PI / 4096.0;
        assert!(hi - lo > 0.9, "the manoeuvre is hard: pitch {lo}..{hi}");
        assert!(worst < 1e-5 * count, "worst angle error {worst:e} rad");
    }

    #[test]
    fn zero_input_settles_at_rest_pitch() {
        let model = Model::default();
        let x0 = RateState {
            angle: Axes::new(0.0, 0.0),
            ..Default::default()
        };
        let mut p = Plant::new(model, &x0, Faults::default(), 1e-3);
        for _ in 0..600 {
            p.advance(Axes::splat(0.0), 1.0);
        }
        assert!(
            (p.state().angle.v - model.rest_pitch()).abs() < 1e-3,
            "{:?}",
            p.state()
        );
    }

    #[test]
    fn constant_main_input_settles_at_closed_form_pitch() {
        let model = Model::default();
        // From the rest pitch (from level, the light damping lets the beam swing over the top:
        // the model has no mechanical stops).
        let x0 = RateState {
            angle: Axes::new(0.0, model.rest_pitch()),
            ..Default::default()
        };
        let mut p = Plant::new(model, &x0, Faults::default(), 1e-3);
        for _ in 0..900 {
            p.advance(Axes::new(0.0, 0.7), 1.0);
        }
        assert!(
            (p.state().angle.v - (-0.083)).abs() < 2e-3,
            "{:?}",
            p.state()
        );
    }

    #[test]
    fn thrust_loss_is_scheduled() {
        let f = Faults {
            main_thrust_loss: Some(ThrustLoss {
                loss: 0.5,
                start_s: 20.0,
                end_s: Some(35.0),
            }),
            ..Default::default()
        };
        assert_eq!(f.at(19.99).0.v, 1.0);
        assert_eq!(f.at(20.0).0.v, 0.5);
        assert_eq!(f.at(35.0).0.v, 1.0);
    }

    #[test]
    fn quantization_and_seeded_noise() {
        let s = Sensor::new(SensorConfig::default());
        let q = 2.0 * std::f64::consts::PI / 4096.0;
        assert!((s.quantize(0.1) - 0.1).abs() <= q / 2.0 + 1e-15);
        assert_eq!(s.quantize(0.1 + q * 0.1), s.quantize(0.1));
        let cfg = SensorConfig {
            noise_std_rad: 0.01,
            encoder_ppr: 1 << 30,
            ..Default::default()
        };
        let truth = RateState::default();
        let a: Vec<f64> = (0..5)
            .scan(Sensor::new(cfg), |s, _| {
                Some(s.measure(&truth, Axes::splat(0.0)).angle.h)
            })
            .collect();
        let b: Vec<f64> = (0..5)
            .scan(Sensor::new(cfg), |s, _| {
                Some(s.measure(&truth, Axes::splat(0.0)).angle.h)
            })
            .collect();
        assert_eq!(a, b);
        assert!(a.iter().any(|x| *x != 0.0));
    }
}
