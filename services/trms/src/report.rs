//! The machine-readable summary of a run (`summary.json`, `--json`).

use serde::Serialize;
use trms_core::indices::{Indices, Recovery};
use trms_core::Axes;

#[derive(Debug, Serialize)]
pub struct SimSummary {
    pub scenario: String,
    pub controller: String,
    pub cycles: u64,
    pub duration_s: f64,
    pub rate_hz: f64,
    /// Whether the sensor reported true rates (ideal measurement) instead of encoder angles only.
    pub ideal_measurement: bool,
    pub encoder_ppr: u32,
    #[serde(flatten)]
    pub indices: Indices,
    pub diverged: bool,
    /// The largest |angle| of the true state per axis, rad.
    pub max_abs_angle: Axes<f64>,
    /// With a scheduled fault: when the error came back within 0.05 rad for good.
    pub recovery: Option<Recovery>,
    /// The rotors' thrust gain the controller estimated by the end (`[adapt]`), as a factor
    /// of its model's; absent where the law does not estimate it.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub thrust_gain: Option<Axes<f64>>,
    pub wall_time_ms: f64,
}

impl SimSummary {
    pub fn print_human(&self) {
        println!(
            "{} / {}: {} cycles at {} Hz{}{}",
            self.scenario,
            self.controller,
            self.cycles,
            self.rate_hz,
            if self.ideal_measurement {
                ", ideal measurement"
            } else {
                ""
            },
            if self.diverged { ", DIVERGED" } else { "" }
        );
        let i = &self.indices;
        println!("  {:<20} {:>10} {:>12}", "", "yaw (h)", "pitch (v)");
        let row = |name: &str, a: Axes<f64>| println!("  {name:<20} {:>10.3} {:>12.3}", a.h, a.v);
        row("error index", i.error_index);
        row("control index", i.control_index);
        row("RMS error [rad]", i.rms_error);
        row("ITAE [rad s^2]", i.itae);
        row("max |e| settled", i.max_error_settled);
        row("chattering [1/s]", i.chattering);
        row("saturated [%]", i.saturation_fraction * 100.0);
        row("duty rms > 5 Hz", i.duty_rms_above_5hz);
        if let Some(g) = self.thrust_gain {
            row("thrust gain (est.)", g);
        }
        if let Some(r) = &self.recovery {
            match r.recovered_after_s {
                Some(s) => println!(
                    "  fault at {} s: back within {} rad for good after {s:.2} s",
                    r.fault_start_s, r.band_rad
                ),
                None => println!(
                    "  fault at {} s: not back within {} rad by the end",
                    r.fault_start_s, r.band_rad
                ),
            }
        }
        println!("  ({:.1} ms wall)", self.wall_time_ms);
    }
}
