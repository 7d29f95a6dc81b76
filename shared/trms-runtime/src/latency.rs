//! The latency recorder every stage keeps: a pre-allocated HdrHistogram (1 ns .. 10 s, 3
//! significant digits) that counts values outside its range instead of clamping them, with
//! a deadline-miss counter. Recording allocates nothing.

use hdrhistogram::Histogram;
use thiserror::Error;
use trms_contract::summary::LatencySummary;

pub struct Latency {
    pub h: Histogram<u64>,
    pub out_of_range: u64,
    pub deadline_ns: u64,
    pub deadline_misses: u64,
}

#[derive(Debug, Error)]
pub enum HistogramError {
    #[error("histogram: {0}")]
    Decode(String),
}

impl Latency {
    pub fn new(deadline_ns: u64) -> Self {
        Self {
            // Constant, valid bounds: creation cannot fail.
            h: Histogram::new_with_bounds(1, 10_000_000_000, 3).expect("histogram bounds"),
            out_of_range: 0,
            deadline_ns,
            deadline_misses: 0,
        }
    }

    /// One value, ns.
    #[inline]
    pub fn record(&mut self, ns: u64) {
        if ns > self.deadline_ns {
            self.deadline_misses += 1;
        }
        if self.h.record(ns.max(1)).is_err() {
            self.out_of_range += 1;
        }
    }

    /// The time since `start_ns`, ns, against the monotonic clock.
    #[inline]
    pub fn record_since(&mut self, start_ns: u64) {
        self.record(crate::clock::now_ns().saturating_sub(start_ns));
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

    /// The histogram in HdrHistogram's V2 binary format (what other HdrHistogram tools read).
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
    ) -> Result<Self, HistogramError> {
        use hdrhistogram::serialization::Deserializer;
        let h: Histogram<u64> = Deserializer::new()
            .deserialize(&mut std::io::Cursor::new(bytes))
            .map_err(|e| HistogramError::Decode(format!("{e:?}")))?;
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
mod tests {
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

    #[test]
    fn values_beyond_the_range_are_counted_not_clamped() {
        let mut l = Latency::new(5);
        l.record(20_000_000_000);
        l.record(3);
        let s = l.summary();
        assert_eq!((s.count, s.out_of_range, s.deadline_misses), (1, 1, 1));
    }
}
