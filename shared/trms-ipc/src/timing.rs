//! Time against the schedule (never against the previous sample, which hides coordinated
//! omission), and the latency histograms every service keeps.

use hdrhistogram::Histogram;
use nix::time::{clock_gettime, clock_nanosleep, ClockId, ClockNanosleepFlags};
use serde::Serialize;

/// Monotonic clock, ns.
#[inline]
pub fn now_ns() -> u64 {
    let t = clock_gettime(ClockId::CLOCK_MONOTONIC).expect("CLOCK_MONOTONIC");
    t.tv_sec() as u64 * 1_000_000_000 + t.tv_nsec() as u64
}

/// Sleeps until the absolute monotonic time `t_ns` (no drift from relative sleeps).
#[inline]
pub fn sleep_until(t_ns: u64) {
    let ts =
        nix::sys::time::TimeSpec::new((t_ns / 1_000_000_000) as i64, (t_ns % 1_000_000_000) as i64);
    // Restart after a signal: the deadline is absolute, so no time is lost.
    while let Err(nix::errno::Errno::EINTR) = clock_nanosleep(
        ClockId::CLOCK_MONOTONIC,
        ClockNanosleepFlags::TIMER_ABSTIME,
        &ts,
    ) {}
}

/// A pre-allocated latency histogram (1 ns .. 10 s, 3 significant digits) that counts values
/// outside its range instead of clamping them.
pub struct Latency {
    pub h: Histogram<u64>,
    pub out_of_range: u64,
    pub deadline_ns: u64,
    pub deadline_misses: u64,
}

impl Latency {
    pub fn new(deadline_ns: u64) -> Self {
        Self {
            h: Histogram::new_with_bounds(1, 10_000_000_000, 3).expect("histogram bounds"),
            out_of_range: 0,
            deadline_ns,
            deadline_misses: 0,
        }
    }
    #[inline]
    pub fn record(&mut self, ns: u64) {
        if ns > self.deadline_ns {
            self.deadline_misses += 1;
        }
        if self.h.record(ns.max(1)).is_err() {
            self.out_of_range += 1;
        }
    }
    pub fn summary(&self) -> LatencySummary {
        let q = |p: f64| self.h.value_at_quantile(p) as f64 / 1e3;
        LatencySummary {
            count: self.h.len(),
            p50: q(0.5),
            p90: q(0.9),
            p99: q(0.99),
            p999: q(0.999),
            p9999: q(0.9999),
            max: self.h.max() as f64 / 1e3,
            out_of_range: self.out_of_range,
            deadline_us: self.deadline_ns as f64 / 1e3,
            deadline_misses: self.deadline_misses,
        }
    }
}

/// Percentiles in microseconds.
#[derive(Debug, Clone, Copy, Serialize, serde::Deserialize, Default)]
pub struct LatencySummary {
    pub count: u64,
    pub p50: f64,
    pub p90: f64,
    pub p99: f64,
    pub p999: f64,
    pub p9999: f64,
    pub max: f64,
    pub out_of_range: u64,
    pub deadline_us: f64,
    pub deadline_misses: u64,
}

impl Latency {
    /// Writes the percentile distribution in HdrHistogram's `.hgrm` text format (values in
    /// microseconds), which the usual HdrHistogram plotters read.
    pub fn write_hgrm(&self, path: &std::path::Path) -> std::io::Result<()> {
        use std::io::Write;
        let mut f = std::io::BufWriter::new(std::fs::File::create(path)?);
        writeln!(
            f,
            "{:>12} {:>14} {:>10} {:>14}\n",
            "Value", "Percentile", "TotalCount", "1/(1-Percentile)"
        )?;
        for v in self.h.iter_quantiles(5) {
            let q = v.quantile_iterated_to();
            let inv = if q < 1.0 {
                format!("{:>14.2}", 1.0 / (1.0 - q))
            } else {
                format!("{:>14}", "")
            };
            writeln!(
                f,
                "{:>12.3} {:>14.12} {:>10} {inv}",
                v.value_iterated_to() as f64 / 1e3,
                q,
                v.count_since_last_iteration()
            )?;
        }
        let s = self.summary();
        writeln!(
            f,
            "#[Mean    = {:>12.3}, StdDeviation   = {:>12.3}]",
            self.h.mean() / 1e3,
            self.h.stdev() / 1e3
        )?;
        writeln!(
            f,
            "#[Max     = {:>12.3}, Total count    = {:>12}]",
            s.max, s.count
        )?;
        writeln!(
            f,
            "#[Out of range = {}, deadline misses = {} (deadline {} us)]",
            s.out_of_range, s.deadline_misses, s.deadline_us
        )?;
        f.flush()
    }
}

impl Latency {
    /// The histogram in HdrHistogram's V2 binary format (what other HdrHistogram tools read),
    /// so that a process can hand its whole distribution to another one, not just percentiles.
    pub fn to_v2_bytes(&self) -> Vec<u8> {
        use hdrhistogram::serialization::{Serializer, V2Serializer};
        let mut out = Vec::new();
        // Serializing into a Vec cannot fail for a histogram built by `new`.
        let _ = V2Serializer::new().serialize(&self.h, &mut out);
        out
    }
    /// The inverse of [`Latency::to_v2_bytes`], with the counters the histogram does not hold.
    pub fn from_v2_bytes(
        bytes: &[u8],
        deadline_ns: u64,
        deadline_misses: u64,
        out_of_range: u64,
    ) -> Result<Self, String> {
        use hdrhistogram::serialization::Deserializer;
        let h: Histogram<u64> = Deserializer::new()
            .deserialize(&mut std::io::Cursor::new(bytes))
            .map_err(|e| format!("histogram: {e:?}"))?;
        Ok(Self {
            h,
            out_of_range,
            deadline_ns,
            deadline_misses,
        })
    }
    /// Adds another histogram of the same quantity (e.g. the same hop in two processes).
    pub fn merge(&mut self, other: &Latency) {
        let _ = self.h.add(&other.h);
        self.out_of_range += other.out_of_range;
        self.deadline_misses += other.deadline_misses;
    }
}

#[cfg(test)]
mod v2_tests {
    use super::Latency;

    #[test]
    fn a_histogram_survives_the_v2_round_trip() {
        let mut l = Latency::new(1000);
        for v in [10, 20, 30, 5000, 123_456] {
            l.record(v);
        }
        let b = l.to_v2_bytes();
        let back = Latency::from_v2_bytes(&b, 1000, l.deadline_misses, 0).unwrap();
        assert_eq!(back.h.len(), 5);
        assert_eq!(back.summary().p50, l.summary().p50);
        assert_eq!(back.summary().max, l.summary().max);
        assert_eq!(back.deadline_misses, 2);
        assert!(Latency::from_v2_bytes(&b[..b.len() / 2], 1000, 0, 0).is_err());
    }
}
