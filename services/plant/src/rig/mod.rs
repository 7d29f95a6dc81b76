//! The plant's hardware boundary. The loop talks to a [`Rig`]: read the sensors, write the
//! rotor duties, let a tick pass. Two backends, chosen by `[rig] backend`:
//!
//! - [`SimRig`] (`sim`): the built-in simulator (the core's RK4 plant and encoder model);
//! - [`ComediRig`] (`comedi`): a data-acquisition board through comedilib, loaded at run
//!   time ([`libcomedi`]), with the channel map and scaling of `[rig]` ([`comedi`],
//!   [`scale`]); [`fake`] is a scripted board for its tests.
//!
//! A failed read or write is an error the loop answers with its safe state in the same tick,
//! never with a stale value.

pub mod comedi;
pub mod daq;
pub mod fake;
pub mod libcomedi;
pub mod scale;
pub mod sim;

pub use comedi::ComediRig;
pub use libcomedi::LibComedi;
pub use sim::SimRig;

use thiserror::Error;
use trms_contract::rig::{Backend, RigSection};
use trms_core::gate::SafeCause;
use trms_core::model::RateState;
use trms_core::plant::Measurement;
use trms_core::Axes;

#[derive(Debug, Error, Clone, Copy, PartialEq, Eq)]
pub enum RigError {
    #[error("sensor read failed")]
    Read,
    #[error("actuator write failed")]
    Write,
}

impl RigError {
    /// The safe-state cause it stands for.
    pub fn cause(self) -> SafeCause {
        match self {
            RigError::Read => SafeCause::SensorRead,
            RigError::Write => SafeCause::ActuatorWrite,
        }
    }
}

pub trait Rig {
    /// Samples the sensors at the start of tick `k` (`applied` is the duty in force, which
    /// the measurement reports), with the true state when the rig knows it (a simulator).
    fn read(
        &mut self,
        k: u64,
        applied: Axes<f64>,
    ) -> Result<(Measurement, Option<RateState>), RigError>;
    /// Drives the rotors with `duty` from now to the next tick.
    fn write(&mut self, k: u64, duty: Axes<f64>) -> Result<(), RigError>;
    /// One tick of `dt` seconds passes (a simulator integrates; hardware does nothing).
    fn pass(&mut self, dt: f64);
    /// The true state, where the rig knows it (a simulator; what a restarted plant resumes
    /// from). Hardware keeps its own state: the beam does not forget where it is.
    fn truth(&self) -> Option<RateState>;
}

/// Why a board could not be used. One line each; the plant exits with its configuration
/// code (2) on any of them, before it publishes anything.
#[derive(Debug, Error)]
pub enum OpenError {
    #[error("cannot load comedilib `{library}` ({reason}); install it (Debian: apt-get install libcomedi0) or set rig.library")]
    Library { library: String, reason: String },
    #[error("`{library}` is not a usable comedilib: no `{symbol}` ({reason})")]
    Symbol {
        library: String,
        symbol: &'static str,
        reason: String,
    },
    #[error("cannot open the comedi device {device}: {reason} (is the board's driver loaded? see docs/rig.md)")]
    Device { device: String, reason: String },
    /// The map does not fit the board.
    #[error("rig.{key}: {reason}")]
    Map { key: String, reason: String },
    #[error("rig.{key}: {call} failed: {reason}")]
    Call {
        key: String,
        call: &'static str,
        reason: String,
    },
}

/// The rig the plant runs: one of the backends, without dynamic dispatch in the loop.
#[allow(
    clippy::large_enum_variant,
    reason = "one per process, built once and kept in place in the loop: no box to chase per tick"
)]
pub enum PlantRig {
    Sim(SimRig),
    Comedi(ComediRig<LibComedi>),
}

impl Rig for PlantRig {
    fn read(
        &mut self,
        k: u64,
        applied: Axes<f64>,
    ) -> Result<(Measurement, Option<RateState>), RigError> {
        match self {
            PlantRig::Sim(r) => r.read(k, applied),
            PlantRig::Comedi(r) => r.read(k, applied),
        }
    }
    fn write(&mut self, k: u64, duty: Axes<f64>) -> Result<(), RigError> {
        match self {
            PlantRig::Sim(r) => r.write(k, duty),
            PlantRig::Comedi(r) => r.write(k, duty),
        }
    }
    fn pass(&mut self, dt: f64) {
        match self {
            PlantRig::Sim(r) => r.pass(dt),
            PlantRig::Comedi(r) => r.pass(dt),
        }
    }
    fn truth(&self) -> Option<RateState> {
        match self {
            PlantRig::Sim(r) => r.truth(),
            PlantRig::Comedi(r) => r.truth(),
        }
    }
}

/// The hardware, opened first thing: a missing library or board, or a map that does not fit
/// it, ends the plant before it opens its ports.
#[allow(clippy::large_enum_variant, reason = "moved once, into the loop's rig")]
pub enum Opened {
    Sim,
    Comedi(ComediRig<LibComedi>),
}

/// Opens the configured backend (`dt`: the loop's period).
pub fn open(rig: &RigSection, dt: f64) -> Result<Opened, OpenError> {
    match rig.backend {
        Backend::Sim => Ok(Opened::Sim),
        Backend::Comedi => {
            let daq = LibComedi::open(&rig.library, &rig.device)?;
            Ok(Opened::Comedi(ComediRig::open(daq, rig, dt)?))
        }
    }
}

impl Opened {
    /// The rig for the loop; `sim` builds the simulator if that is the backend.
    pub fn into_rig(self, sim: impl FnOnce() -> SimRig) -> PlantRig {
        match self {
            Opened::Sim => PlantRig::Sim(sim()),
            Opened::Comedi(r) => PlantRig::Comedi(r),
        }
    }
}
