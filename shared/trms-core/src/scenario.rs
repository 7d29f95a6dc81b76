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
use crate::reference::Shape;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[cfg_attr(feature = "cli", derive(clap::ValueEnum))]
pub enum ScenarioName {
    Square,
    Sine,
    Stabilize,
    StabilizeLoe,
    #[cfg_attr(feature = "cli", value(name = "stabilize-loe-50"))]
    StabilizeLoe50,
    ExpSine,
    ExpLoad,
}

/// The `--scenario` help of every binary (clap's help must be a constant; a test keeps it
/// complete).
pub const SCENARIO_HELP: &str =
    "Scenario: square, sine, stabilize, stabilize-loe, stabilize-loe-50, exp-sine, exp-load";

impl ScenarioName {
    pub const ALL: [ScenarioName; 7] = [
        ScenarioName::Square,
        ScenarioName::Sine,
        ScenarioName::Stabilize,
        ScenarioName::StabilizeLoe,
        ScenarioName::StabilizeLoe50,
        ScenarioName::ExpSine,
        ScenarioName::ExpLoad,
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
            ScenarioName::StabilizeLoe => (
                zero,
                paper_x0(0.5),
                Faults {
                    main_thrust_loss: Some(ThrustLoss {
                        loss: 0.2,
                        start_s: 20.0,
                        end_s: None,
                    }),
                    ..Default::default()
                },
            ),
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
        };
        Self {
            name,
            shape,
            x0,
            faults,
            duration_s: 50.0,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_help_names_every_scenario() {
        let listed: Vec<&str> = SCENARIO_HELP
            .trim_start_matches("Scenario: ")
            .split(", ")
            .collect();
        let all: Vec<&str> = ScenarioName::ALL.iter().map(|n| n.name()).collect();
        assert_eq!(listed, all);
    }
}
