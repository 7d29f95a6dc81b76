//! Performance indices, accumulated tick by tick without allocation.
//!
//! - error / control index (paper Tables 1-2): sum of `|e|` / `|u|` at t = 0, 0.05, ... s;
//! - RMS error and ITAE (`int t |e| dt`) over every tick;
//! - max `|e|` after settling: ignoring a window after the start and after each step of
//!   the raw reference;
//! - chattering: total variation of `u` per second;
//! - fraction of ticks in saturation.

use crate::axes::Axes;
use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Indices {
    pub error_index: Axes<f64>,
    pub control_index: Axes<f64>,
    pub rms_error: Axes<f64>,
    pub itae: Axes<f64>,
    pub max_error_settled: Axes<f64>,
    pub chattering: Axes<f64>,
    pub saturation_fraction: Axes<f64>,
    /// How many samples the error and control indices summed.
    pub index_samples: u64,
}

#[derive(Debug, Clone)]
pub struct IndexAccumulator {
    dt: f64,
    sample_every: u64,
    settle_ticks: u64,
    duty_min: Axes<f64>,
    duty_max: Axes<f64>,
    ticks: u64,
    since_step: u64,
    prev_raw: Option<Axes<f64>>,
    prev_u: Option<Axes<f64>>,
    error_index: Axes<f64>,
    control_index: Axes<f64>,
    sq_err: Axes<f64>,
    itae: Axes<f64>,
    max_settled: Axes<f64>,
    tv: Axes<f64>,
    sat: Axes<f64>,
    index_samples: u64,
}

impl IndexAccumulator {
    pub fn new(
        dt: f64,
        sample_every: u64,
        settle_s: f64,
        duty_min: Axes<f64>,
        duty_max: Axes<f64>,
    ) -> Self {
        let z = Axes::splat(0.0);
        Self {
            dt,
            sample_every: sample_every.max(1),
            settle_ticks: (settle_s / dt).round() as u64,
            duty_min,
            duty_max,
            ticks: 0,
            since_step: 0,
            prev_raw: None,
            prev_u: None,
            error_index: z,
            control_index: z,
            sq_err: z,
            itae: z,
            max_settled: z,
            tv: z,
            sat: z,
            index_samples: 0,
        }
    }

    /// Tick `k`: raw reference, true angles, applied duty.
    #[inline]
    pub fn push(&mut self, k: u64, raw_ref: Axes<f64>, angle: Axes<f64>, duty: Axes<f64>) {
        let e = (raw_ref - angle).map(f64::abs);
        let t = k as f64 * self.dt;
        if k.is_multiple_of(self.sample_every) {
            self.error_index = self.error_index + e;
            self.control_index = self.control_index + duty.map(f64::abs);
            self.index_samples += 1;
        }
        self.sq_err = self.sq_err + e * e;
        self.itae = self.itae + e * (t * self.dt);
        if let Some(p) = self.prev_raw {
            if (p.h - raw_ref.h).abs() > 1e-9 || (p.v - raw_ref.v).abs() > 1e-9 {
                self.since_step = 0;
            }
        }
        self.prev_raw = Some(raw_ref);
        if self.since_step >= self.settle_ticks {
            self.max_settled = self.max_settled.zip(e, f64::max);
        }
        self.since_step += 1;
        if let Some(p) = self.prev_u {
            self.tv = self.tv + (duty - p).map(f64::abs);
        }
        self.prev_u = Some(duty);
        let at = |u: f64, lo: f64, hi: f64| {
            if u >= hi - 1e-9 || u <= lo + 1e-9 {
                1.0
            } else {
                0.0
            }
        };
        self.sat = self.sat
            + Axes::new(
                at(duty.h, self.duty_min.h, self.duty_max.h),
                at(duty.v, self.duty_min.v, self.duty_max.v),
            );
        self.ticks += 1;
    }

    pub fn finish(&self) -> Indices {
        let n = self.ticks.max(1) as f64;
        let duration = (self.ticks.saturating_sub(1)).max(1) as f64 * self.dt;
        Indices {
            error_index: self.error_index,
            control_index: self.control_index,
            rms_error: (self.sq_err / n).map(f64::sqrt),
            itae: self.itae,
            max_error_settled: self.max_settled,
            chattering: self.tv / duration,
            saturation_fraction: self.sat / n,
            index_samples: self.index_samples,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn paper_sampling_gives_1001_samples_over_50_s() {
        let mut acc = IndexAccumulator::new(1e-3, 50, 5.0, Axes::splat(-1.0), Axes::splat(1.0));
        for k in 0..=50_000 {
            acc.push(
                k,
                Axes::new(1.0, 0.0),
                Axes::new(0.0, 0.5),
                Axes::new(0.5, 0.0),
            );
        }
        let i = acc.finish();
        assert_eq!(i.index_samples, 1001);
        assert!((i.error_index.h - 1001.0).abs() < 1e-9 && (i.error_index.v - 500.5).abs() < 1e-9);
        assert!((i.control_index.h - 500.5).abs() < 1e-9 && i.control_index.v == 0.0);
        assert_eq!(i.chattering.h, 0.0);
    }

    #[test]
    fn chattering_is_total_variation_per_second() {
        let mut acc = IndexAccumulator::new(1e-3, 50, 5.0, Axes::splat(-1.0), Axes::splat(1.0));
        for k in 0..=1000 {
            let u = if k % 2 == 0 { 0.1 } else { -0.1 };
            acc.push(k, Axes::splat(0.0), Axes::splat(0.0), Axes::new(u, 1.0));
        }
        let i = acc.finish();
        assert!((i.chattering.h - 200.0).abs() < 1e-9, "{}", i.chattering.h);
        assert_eq!(i.saturation_fraction.v, 1.0);
        assert_eq!(i.saturation_fraction.h, 0.0);
    }
}
