//! The simulated rig: the core's RK4 plant and encoder model behind the same boundary as
//! hardware.
//!
//! For fault-injection tests and rig rehearsals, [`IoFaults`] makes the simulator's reads or
//! writes fail over configured windows of run time (`[stack.io_faults]`).

use super::{Rig, RigError};
use trms_contract::stack::IoFaults;
use trms_core::model::RateState;
use trms_core::plant::{Measurement, Plant, Sensor};
use trms_core::Axes;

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
