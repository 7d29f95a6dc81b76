//! The paper's scenarios (spec section 3), plus a second loss-of-effectiveness case.
//!
//! With the default thrust map a 50 % main-rotor loss leaves at most 0.413 N against the
//! 0.645 N needed to hold level pitch; the largest loss at which pitch 0 stays reachable is
//! about 22 %. So `stabilize-loe` runs the paper's fault at a feasible 20 %, and
//! `stabilize-loe-50` runs the paper's 50 % for 15 s and then ends it, to show the loop
//! saturating cleanly, settling where physics allows and recovering. `stabilize` holds level
//! with no fault at all: the quiet background that process-level fault injection needs (a
//! scheduled thrust loss would be one more fault inside every measured recovery).

use crate::axes::Axes;
use crate::model::{Model, RateState};
use crate::plant::{Faults, LoadTorque, ThrustLoss};
use crate::reference::{Shape, Steps, MAX_STEPS};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[cfg_attr(feature = "cli", derive(clap::ValueEnum))]
pub enum ScenarioName {
    /// The paper's square wave: 0.025 Hz, yaw 0.5 / pitch 0.2 rad, from pitch -0.5 at rest.
    Square,
    /// The paper's sine: 0.025 Hz, yaw 0.5 / pitch 0.2 rad, from pitch -0.5 at rest.
    Sine,
    /// Hold level from yaw 0.5, pitch -0.5, no fault (the background of fault injection).
    Stabilize,
    /// Hold level; the main rotor loses 20 % of its thrust at 20 s.
    StabilizeLoe,
    /// Hold level; the main rotor loses 50 % of its thrust from 20 to 35 s.
    #[cfg_attr(feature = "cli", value(name = "stabilize-loe-50"))]
    StabilizeLoe50,
    /// The paper's rig experiment (section 6): sine 0.05 Hz, yaw 1.57 / pitch 0.35 rad, from rest.
    ExpSine,
    /// The paper's rig experiment with a load: hold level from rest, -0.01 N m on pitch from 25 s.
    ExpLoad,
    /// Held out from tuning: a random sequence of steps of mixed sizes (seed 2024).
    Steps,
    /// Held out from tuning: the paper's sine at another frequency (0.04 Hz).
    SineFast,
    // The tuner's own cases, never reported as results.
    /// The tuner's: a square wave of other amplitudes and period.
    TrainSquare,
    /// The tuner's: a sine of other amplitudes and frequency.
    TrainSine,
    /// The tuner's: other random steps (seed 11).
    TrainSteps,
    /// The tuner's: a 20 % loss at another time and set-point.
    TrainLoe,
}

/// Seeds of the random step sequences: the held-out one and the tuner's.
pub const HELD_OUT_STEPS_SEED: u64 = 2024;
pub const TRAIN_STEPS_SEED: u64 = 11;

impl ScenarioName {
    pub const ALL: [ScenarioName; 13] = [
        ScenarioName::Square,
        ScenarioName::Sine,
        ScenarioName::Stabilize,
        ScenarioName::StabilizeLoe,
        ScenarioName::StabilizeLoe50,
        ScenarioName::ExpSine,
        ScenarioName::ExpLoad,
        ScenarioName::Steps,
        ScenarioName::SineFast,
        ScenarioName::TrainSquare,
        ScenarioName::TrainSine,
        ScenarioName::TrainSteps,
        ScenarioName::TrainLoe,
    ];

    /// The cases `trms tune` scores (and nothing else does).
    pub const TRAINING: [ScenarioName; 4] = [
        ScenarioName::TrainSquare,
        ScenarioName::TrainSine,
        ScenarioName::TrainSteps,
        ScenarioName::TrainLoe,
    ];
    pub fn name(&self) -> &'static str {
        match self {
            ScenarioName::Square => "square",
            ScenarioName::Sine => "sine",
            ScenarioName::Stabilize => "stabilize",
            ScenarioName::StabilizeLoe => "stabilize-loe",
            ScenarioName::StabilizeLoe50 => "stabilize-loe-50",
            ScenarioName::ExpSine => "exp-sine",
            ScenarioName::ExpLoad => "exp-load",
            ScenarioName::Steps => "steps",
            ScenarioName::SineFast => "sine-fast",
            ScenarioName::TrainSquare => "train-square",
            ScenarioName::TrainSine => "train-sine",
            ScenarioName::TrainSteps => "train-steps",
            ScenarioName::TrainLoe => "train-loe",
        }
    }
}

impl std::str::FromStr for ScenarioName {
    type Err = crate::UnknownName;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        ScenarioName::ALL
            .into_iter()
            .find(|n| n.name() == s)
            .ok_or_else(|| {
                crate::UnknownName::new("scenario", s, ScenarioName::ALL.map(|n| n.name()))
            })
    }
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Scenario {
    pub name: ScenarioName,
    pub shape: Shape,
    pub x0: RateState,
    pub faults: Faults,
    pub duration_s: f64,
}

impl Scenario {
    pub fn new(name: ScenarioName, model: &Model) -> Self {
        let paper_x0 = |yaw: f64| RateState {
            angle: Axes::new(yaw, -0.5),
            ..Default::default()
        };
        let rest_x0 = RateState {
            angle: Axes::new(0.0, model.rest_pitch()),
            ..Default::default()
        };
        let zero = Shape::Constant {
            value_rad: Axes::splat(0.0),
        };
        let loss = |loss: f64, start_s: f64| Faults {
            main_thrust_loss: Some(ThrustLoss {
                loss,
                start_s,
                end_s: None,
            }),
            ..Default::default()
        };
        let (shape, x0, faults) = match name {
            ScenarioName::Square => (
                Shape::Square {
                    freq_hz: 0.025,
                    amp_rad: Axes::new(0.5, 0.2),
                },
                paper_x0(0.0),
                Faults::default(),
            ),
            ScenarioName::Sine => (
                Shape::Sine {
                    freq_hz: 0.025,
                    amp_rad: Axes::new(0.5, 0.2),
                },
                paper_x0(0.0),
                Faults::default(),
            ),
            ScenarioName::Stabilize => (zero, paper_x0(0.5), Faults::default()),
            ScenarioName::StabilizeLoe => (zero, paper_x0(0.5), loss(0.2, 20.0)),
            ScenarioName::StabilizeLoe50 => (
                zero,
                paper_x0(0.5),
                Faults {
                    main_thrust_loss: Some(ThrustLoss {
                        loss: 0.5,
                        start_s: 20.0,
                        end_s: Some(35.0),
                    }),
                    ..Default::default()
                },
            ),
            ScenarioName::ExpSine => (
                Shape::Sine {
                    freq_hz: 0.05,
                    amp_rad: Axes::new(1.57, 0.35),
                },
                rest_x0,
                Faults::default(),
            ),
            ScenarioName::ExpLoad => (
                zero,
                rest_x0,
                Faults {
                    // Nose-down 0.01 N m from mid-run: needs ~0.04 N more main thrust,
                    // inside the ~0.18 N margin above hover.
                    pitch_load: Some(LoadTorque {
                        torque_nm: -0.01,
                        start_s: 25.0,
                        end_s: None,
                    }),
                    ..Default::default()
                },
            ),
            ScenarioName::Steps => (
                Shape::Steps(random_steps(HELD_OUT_STEPS_SEED, 50.0)),
                paper_x0(0.0),
                Faults::default(),
            ),
            ScenarioName::SineFast => (
                Shape::Sine {
                    freq_hz: 0.04,
                    amp_rad: Axes::new(0.5, 0.2),
                },
                paper_x0(0.0),
                Faults::default(),
            ),
            ScenarioName::TrainSquare => (
                Shape::Square {
                    freq_hz: 0.03,
                    amp_rad: Axes::new(0.4, 0.15),
                },
                paper_x0(0.0),
                Faults::default(),
            ),
            ScenarioName::TrainSine => (
                Shape::Sine {
                    freq_hz: 0.02,
                    amp_rad: Axes::new(0.6, 0.15),
                },
                paper_x0(0.0),
                Faults::default(),
            ),
            ScenarioName::TrainSteps => (
                Shape::Steps(random_steps(TRAIN_STEPS_SEED, 50.0)),
                paper_x0(0.0),
                Faults::default(),
            ),
            ScenarioName::TrainLoe => (
                Shape::Constant {
                    value_rad: Axes::new(0.3, 0.0),
                },
                paper_x0(-0.2),
                loss(0.2, 15.0),
            ),
        };
        Self {
            name,
            shape,
            x0,
            faults,
            duration_s: 50.0,
        }
    }

    /// Whether the tuner scores this scenario (it must never score a reported one).
    pub fn is_training(&self) -> bool {
        ScenarioName::TRAINING.contains(&self.name)
    }
}

/// A random sequence of set-points of mixed sizes: holds of 4 to 8 s, yaw in [-0.8, 0.8]
/// and pitch in [-0.3, 0.25] rad (the main rotor holds +0.25 at 95 % duty), drawn from
/// `seed`, covering `duration_s`.
pub fn random_steps(seed: u64, duration_s: f64) -> Steps {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut steps = Vec::with_capacity(MAX_STEPS);
    let mut t = 0.0;
    while t < duration_s && steps.len() < MAX_STEPS {
        let level = Axes::new(rng.gen_range(-0.8..=0.8), rng.gen_range(-0.3..=0.25));
        steps.push((t, level));
        t += rng.gen_range(4.0..=8.0);
    }
    Steps::new(&steps).expect("increasing starts from 0")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn random_steps_are_reproducible_and_mixed() {
        let a = random_steps(HELD_OUT_STEPS_SEED, 50.0);
        assert_eq!(a, random_steps(HELD_OUT_STEPS_SEED, 50.0));
        assert_ne!(a, random_steps(TRAIN_STEPS_SEED, 50.0));
        assert!(a.len() >= 7, "{} steps", a.len());
        let sizes: Vec<f64> = (1..a.len())
            .map(|i| (a.get(i).unwrap().1 - a.get(i - 1).unwrap().1).h.abs())
            .collect();
        let (lo, hi) = sizes
            .iter()
            .fold((f64::MAX, 0.0f64), |(l, h), &x| (l.min(x), h.max(x)));
        assert!(lo < 0.4 && hi > 0.8, "step sizes {sizes:?}");
    }

    #[test]
    fn training_is_apart_from_everything_reported() {
        let m = Model::default();
        for n in ScenarioName::ALL {
            let s = Scenario::new(n, &m);
            assert_eq!(
                s.is_training(),
                n.name().starts_with("train-"),
                "{}",
                n.name()
            );
        }
    }

    /// The command line's names (clap's) are the names the summaries, logs and `FromStr`
    /// use, for every scenario and law.
    #[cfg(feature = "cli")]
    #[test]
    fn command_line_names_are_the_names() {
        use clap::ValueEnum;
        for n in ScenarioName::ALL {
            let v = n.to_possible_value().expect("a named scenario");
            assert_eq!(v.get_name(), n.name());
            assert_eq!(n.name().parse::<ScenarioName>(), Ok(n));
        }
        for l in crate::control::LawKind::ALL {
            let v = l.to_possible_value().expect("a named law");
            assert_eq!(v.get_name(), l.name());
            assert_eq!(l.name().parse::<crate::control::LawKind>().ok(), Some(l));
        }
        assert_eq!(
            ScenarioName::value_variants().len(),
            ScenarioName::ALL.len()
        );
        assert_eq!(
            crate::control::LawKind::value_variants().len(),
            crate::control::LawKind::ALL.len()
        );
    }
}
