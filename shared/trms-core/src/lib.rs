//! The pure functional core of the TRMS control stack.
//!
//! Everything here is mathematics over fixed-size state: no IPC, no clock, no file or network
//! I/O, no allocation inside a step. The in-process simulator (`trms sim`) and the
//! multi-process services call the *same* step functions, which is what lets a shared-memory
//! run reproduce a simulation bit for bit.
//!
//! Layout, one concept per module:
//! - [`axes`]: the two-axis value type used for every yaw/pitch pair.
//! - [`params`]: the physical parameter set (serde), with validation.
//! - [`model`]: the TRMS equations (spec section 1) and the control-model terms (section 2).
//! - [`plant`]: the simulated rig: RK4 integration, faults, sensor model.
//! - [`reach`]: what the plant can do at all: the pitch envelope under extreme duties.
//! - [`lti`]: exact zero-order-hold discretisation of linear filters.
//! - [`levant`]: Levant's robust exact differentiators.
//! - [`eso`]: the model-based state observer, the alternative for the angle rates.
//! - [`observer`]: rate estimation, actuator-state propagation and the SMDO.
//! - [`reference`]: reference signals, their segments and the smooth prefilter.
//! - [`plan`]: the model-predictive plan through the rotor lag (reference and feed-forward).
//! - [`adapt`]: the rotors' thrust gain, estimated on line for the plan and the law.
//! - [`control`]: the SMDO-SMC law and the PID and classical SMC baselines.
//! - [`scenario`]: the paper's scenarios.
//! - [`indices`]: tracking and control indices.
//! - [`config`]: the whole run configuration (TOML), with validation.
//! - [`sim`]: the closed loop in-process, with the one-sample computation delay.
//! - [`gate`]: the plant's safety gate (which duty reaches the rotors).

pub mod adapt;
pub mod axes;
pub mod config;
pub mod control;
pub mod eso;
pub mod gate;
pub mod indices;
pub mod levant;
pub mod lti;
pub mod model;
pub mod observer;
pub mod params;
pub mod plan;
pub mod plant;
pub mod reach;
pub mod reference;
pub mod scenario;
pub mod sim;

pub use axes::Axes;

/// A name that is not one of a closed set (a scenario, a control law).
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("unknown {what} `{given}` (expected one of: {})", expected.join(", "))]
pub struct UnknownName {
    pub what: &'static str,
    pub given: String,
    pub expected: Vec<&'static str>,
}

impl UnknownName {
    pub fn new<const N: usize>(
        what: &'static str,
        given: &str,
        expected: [&'static str; N],
    ) -> Self {
        Self {
            what,
            given: given.to_string(),
            expected: expected.to_vec(),
        }
    }
}
