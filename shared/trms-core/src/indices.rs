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
    /// RMS of the duty's content above 5 Hz (4th-order Butterworth high-pass): the part of
    /// the duty a motor only heats up with.
    pub duty_rms_above_5hz: Axes<f64>,
    /// How many samples the error and control indices summed.
    pub index_samples: u64,
}

/// A 4th-order Butterworth high-pass as two biquads (bilinear transform, pre-warped).
#[derive(Debug, Clone, Copy)]
struct HighPass {
    coef: [[f64; 5]; 2],
    state: [[f64; 2]; 2],
}

impl HighPass {
    fn new(cutoff_hz: f64, dt: f64) -> Self {
        let k = (std::f64::consts::PI * cutoff_hz * dt).tan();
        let coef = [0.765_366_864_730_18, 1.847_759_065_022_57].map(|a| {
            // s^2 / (s^2 + a s + 1), s -> (1 - z^-1) / (k (1 + z^-1)).
            let n = 1.0 + a * k + k * k;
            [
                1.0 / n,
                -2.0 / n,
                1.0 / n,
                2.0 * (k * k - 1.0) / n,
                (1.0 - a * k + k * k) / n,
            ]
        });
        Self {
            coef,
            state: [[0.0; 2]; 2],
        }
    }

    /// Transposed direct form II.
    #[inline]
    fn step(&mut self, x: f64) -> f64 {
        let mut y = x;
        for (c, s) in self.coef.iter().zip(self.state.iter_mut()) {
            let out = c[0] * y + s[0];
            s[0] = c[1] * y - c[3] * out + s[1];
            s[1] = c[2] * y - c[4] * out;
            y = out;
        }
        y
    }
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
    hp: Axes<HighPass>,
    hf_sq: Axes<f64>,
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
            hp: Axes::splat(HighPass::new(5.0, dt)),
            hf_sq: z,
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
        } else {
            // Start the high-pass at the first duty, so the start is no step.
            for _ in 0..2000 {
                self.hp.h.step(duty.h);
                self.hp.v.step(duty.v);
            }
        }
        let hf = Axes::new(self.hp.h.step(duty.h), self.hp.v.step(duty.v));
        self.hf_sq = self.hf_sq + hf * hf;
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
            duty_rms_above_5hz: (self.hf_sq / n).map(f64::sqrt),
            index_samples: self.index_samples,
        }
    }
}

/// How a fault was ridden out: from its start, when the error came back within `band` on
/// both axes and stayed there to the end of the run.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Recovery {
    pub fault_start_s: f64,
    pub band_rad: f64,
    /// Seconds after the start from which the error stayed inside the band (0: it never
    /// left); `None`: still outside at the end of the run.
    pub recovered_after_s: Option<f64>,
    /// The largest error after the start, per axis, rad.
    pub worst_error: Axes<f64>,
}

/// Accumulates a [`Recovery`] tick by tick.
#[derive(Debug, Clone, Copy)]
pub struct RecoveryMeter {
    start_s: f64,
    band: f64,
    last_outside_s: Option<f64>,
    last_s: f64,
    worst: Axes<f64>,
}

impl RecoveryMeter {
    pub fn new(fault_start_s: f64, band_rad: f64) -> Self {
        Self {
            start_s: fault_start_s,
            band: band_rad,
            last_outside_s: None,
            last_s: fault_start_s,
            worst: Axes::splat(0.0),
        }
    }

    #[inline]
    pub fn push(&mut self, t_s: f64, error: Axes<f64>) {
        if t_s < self.start_s {
            return;
        }
        let e = error.map(f64::abs);
        self.worst = self.worst.zip(e, f64::max);
        if !(e.h <= self.band && e.v <= self.band) {
            self.last_outside_s = Some(t_s);
        }
        self.last_s = t_s;
    }

    pub fn finish(&self) -> Recovery {
        let recovered_after_s = match self.last_outside_s {
            None => Some(0.0),
            Some(t) if t < self.last_s => Some(t - self.start_s),
            Some(_) => None,
        };
        Recovery {
            fault_start_s: self.start_s,
            band_rad: self.band,
            recovered_after_s,
            worst_error: self.worst,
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

    #[test]
    fn recovery_is_the_last_exit_from_the_band() {
        let mut m = RecoveryMeter::new(10.0, 0.05);
        for (t, e) in [
            (5.0, 1.0),
            (10.0, 0.01),
            (11.0, 0.3),
            (12.5, 0.06),
            (13.0, 0.04),
            (20.0, 0.0),
        ] {
            m.push(t, Axes::new(0.0, e));
        }
        let r = m.finish();
        assert_eq!(r.recovered_after_s, Some(2.5));
        assert_eq!(r.worst_error.v, 0.3);
        let mut m = RecoveryMeter::new(0.0, 0.05);
        m.push(0.0, Axes::splat(0.0));
        m.push(1.0, Axes::new(0.2, 0.0));
        assert_eq!(m.finish().recovered_after_s, None);
    }

    /// The high-pass passes a 50 Hz duty wobble and stops a 0.5 Hz one.
    #[test]
    fn duty_above_5_hz_is_measured() {
        let run = |f: f64| {
            let mut acc = IndexAccumulator::new(1e-3, 50, 5.0, Axes::splat(-1.0), Axes::splat(1.0));
            for k in 0..20_000u64 {
                let u = 0.5 + 0.1 * (2.0 * std::f64::consts::PI * f * k as f64 * 1e-3).sin();
                acc.push(k, Axes::splat(0.0), Axes::splat(0.0), Axes::splat(u));
            }
            acc.finish().duty_rms_above_5hz.v
        };
        let amp_rms = 0.1 / 2f64.sqrt();
        assert!(
            (run(50.0) - amp_rms).abs() < 0.01 * amp_rms,
            "{}",
            run(50.0)
        );
        assert!(run(0.5) < 3e-3 * amp_rms, "{}", run(0.5));
    }
}
