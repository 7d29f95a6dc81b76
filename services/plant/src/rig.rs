//! The plant's hardware boundary. The loop talks to a [`Rig`]: read the sensors, write the
//! rotor duties, let a tick pass. [`SimRig`] is the built-in simulator (the core's RK4 plant
//! and encoder model); a driver for a real TRMS (a DAQ card, a USB adapter) implements the
//! same three calls. A failed read or write is an error the loop answers with its safe state
//! in the same tick, never with a stale value.
//!
//! For fault-injection tests and rig rehearsals, [`IoFaults`] makes the simulator's reads or
//! writes fail over configured windows of run time (`[stack.io_faults]`).

use thiserror::Error;
use trms_contract::stack::IoFaults;
use trms_core::gate::SafeCause;
use trms_core::model::RateState;
use trms_core::plant::{Measurement, Plant, Sensor};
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

/// The simulated rig: the core's plant model behind the same boundary as hardware.
pub struct SimRig {
    pub plant: Plant,
    sensor: Sensor,
    faults: IoFaults,
    dt: f64,
    /// The duty the rotors actually receive (a failed write leaves the previous one).
    driven: Axes<f64>,
}

impl SimRig {
    pub fn new(plant: Plant, sensor: Sensor, faults: IoFaults, dt: f64) -> Self {
        Self {
            plant,
            sensor,
            faults,
            dt,
            driven: Axes::splat(0.0),
        }
    }
}

impl Rig for SimRig {
    fn read(
        &mut self,
        k: u64,
        applied: Axes<f64>,
    ) -> Result<(Measurement, Option<RateState>), RigError> {
        if self.faults.read_fails_at(k as f64 * self.dt) {
            return Err(RigError::Read);
        }
        let truth = self.plant.state();
        Ok((self.sensor.measure(&truth, applied), Some(truth)))
    }
    fn write(&mut self, k: u64, duty: Axes<f64>) -> Result<(), RigError> {
        if self.faults.write_fails_at(k as f64 * self.dt) {
            return Err(RigError::Write);
        }
        self.driven = duty;
        Ok(())
    }
    fn pass(&mut self, dt: f64) {
        self.plant.advance(self.driven, dt);
    }
    fn truth(&self) -> Option<RateState> {
        Some(self.plant.state())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use trms_core::config::Config;
    use trms_core::scenario::{Scenario, ScenarioName};

    fn rig(faults: IoFaults) -> SimRig {
        let cfg = Config::default();
        let model = cfg.model().unwrap();
        let sc = Scenario::new(ScenarioName::Sine, &model);
        let dt = cfg.loop_.dt();
        SimRig::new(
            Plant::new(model, &sc.x0, sc.faults, dt / 4.0),
            Sensor::new(cfg.sensor),
            faults,
            dt,
        )
    }

    #[test]
    fn configured_windows_fail_reads_and_writes_and_nothing_else() {
        let mut r = rig(IoFaults {
            read_failures: vec![[0.010, 0.020]],
            write_failures: vec![[0.030, 0.031]],
        });
        let z = Axes::splat(0.0);
        assert!(r.read(9, z).is_ok());
        assert_eq!(r.read(10, z).unwrap_err(), RigError::Read);
        assert_eq!(r.read(19, z).unwrap_err(), RigError::Read);
        assert!(r.read(20, z).is_ok(), "the window is half-open");
        assert!(r.write(29, Axes::splat(0.5)).is_ok());
        assert_eq!(r.write(30, z).unwrap_err(), RigError::Write);
        // A failed write leaves the rotors on the previous duty.
        assert_eq!(r.driven, Axes::splat(0.5));
        assert!(r.write(31, z).is_ok());
    }
}
