//! What one benchmark run measures: decided entirely before any process starts, passed to
//! every stage process as JSON, so that all of them agree on the graph (copper-rs's
//! static-first rule: nothing is discovered on the timed path).

use serde::{Deserialize, Serialize};
use std::path::PathBuf;
use thiserror::Error;

/// How samples travel between the stage processes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum TransportKind {
    /// iceoryx2 publish-subscribe in shared memory (zero-copy), woken by an iceoryx2 event.
    Iceoryx2,
    /// Unix domain datagram sockets, one connected socket per receiver.
    Uds,
    /// UDP on 127.0.0.1, one connected socket per receiver, messages split into datagrams of
    /// at most 65,000 bytes.
    Udp,
}

/// How a stage waits for its input.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum WaitKind {
    /// Sleep in the kernel until woken by the sender (iceoryx2 listener, blocking `recv`).
    Block,
    /// Busy-poll the input until it arrives (burns the core the whole time).
    Spin,
    /// Busy-poll for `spin_us`, then block.
    Hybrid,
    /// Time-triggered: sleep until just before the input is due (offset learned from the
    /// measured arrivals and the timer's own lateness), busy-poll briefly, then block.
    Timed,
}

impl TransportKind {
    pub const ALL: [TransportKind; 3] = [Self::Iceoryx2, Self::Uds, Self::Udp];
    pub fn name(self) -> &'static str {
        match self {
            Self::Iceoryx2 => "iceoryx2",
            Self::Uds => "uds",
            Self::Udp => "udp",
        }
    }
}

impl WaitKind {
    pub const ALL: [WaitKind; 4] = [Self::Block, Self::Spin, Self::Hybrid, Self::Timed];
    pub fn name(self) -> &'static str {
        match self {
            Self::Block => "block",
            Self::Spin => "spin",
            Self::Hybrid => "hybrid",
            Self::Timed => "timed",
        }
    }
}

/// Largest message the benchmark sends (the matrix goes up to 64 KiB).
pub const MAX_PAYLOAD_BYTES: usize = 1 << 20;
/// Highest loop rate accepted (the loop needs a few tens of microseconds per cycle here).
pub const MAX_RATE_HZ: f64 = 20_000.0;

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct LoopSpec {
    pub transport: TransportKind,
    pub wait: WaitKind,
    /// Loop rate; 0 runs back-to-back (each tick starts when the previous command arrived).
    pub rate_hz: f64,
    pub duration_s: f64,
    /// Passive subscribers (separate processes) on each of the three topics.
    pub extra_subscribers: usize,
    /// Requested message size; a message is never smaller than its sample.
    pub payload_bytes: usize,
    /// Busy-poll budget of the hybrid strategy, us.
    pub spin_us: u64,
    /// iceoryx2 prefix of this run (unique per run).
    pub prefix: String,
    /// Where the stages meet (socket files, port files, ready marks) and leave results.
    pub rendezvous: PathBuf,
}

#[derive(Debug, Error, PartialEq)]
pub enum SpecError {
    #[error("--rate must be 0 (back-to-back) or between 1 and {MAX_RATE_HZ} Hz, got {0}")]
    Rate(f64),
    #[error("--duration must be positive, finite and at most 3600 s, got {0}")]
    Duration(f64),
    #[error("--payload must be between 1 and {MAX_PAYLOAD_BYTES} bytes, got {0}")]
    Payload(usize),
    #[error("--extra-subscribers must be at most 12, got {0}")]
    Subscribers(usize),
    #[error("--spin-us must be at most 1000, got {0}")]
    Spin(u64),
}

impl LoopSpec {
    pub fn validate(&self) -> Result<(), SpecError> {
        let r = self.rate_hz;
        if !(r.is_finite() && (r == 0.0 || (1.0..=MAX_RATE_HZ).contains(&r))) {
            return Err(SpecError::Rate(r));
        }
        let d = self.duration_s;
        if !(d.is_finite() && d > 0.0 && d <= 3600.0) {
            return Err(SpecError::Duration(d));
        }
        if self.payload_bytes == 0 || self.payload_bytes > MAX_PAYLOAD_BYTES {
            return Err(SpecError::Payload(self.payload_bytes));
        }
        if self.extra_subscribers > 12 {
            return Err(SpecError::Subscribers(self.extra_subscribers));
        }
        if self.spin_us > 1000 {
            return Err(SpecError::Spin(self.spin_us));
        }
        Ok(())
    }
    /// Loop period, ns (0 back-to-back).
    pub fn period_ns(&self) -> u64 {
        if self.rate_hz > 0.0 {
            (1e9 / self.rate_hz).round() as u64
        } else {
            0
        }
    }
    /// Ticks the plant runs (back-to-back runs stop on time instead).
    pub fn ticks(&self) -> u64 {
        if self.rate_hz > 0.0 {
            (self.duration_s * self.rate_hz).round().max(1.0) as u64
        } else {
            u64::MAX
        }
    }
    /// One label for tables and plot legends.
    pub fn label(&self) -> String {
        format!("{}/{}", self.transport.name(), self.wait.name())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spec() -> LoopSpec {
        LoopSpec {
            transport: TransportKind::Uds,
            wait: WaitKind::Block,
            rate_hz: 1000.0,
            duration_s: 1.0,
            extra_subscribers: 0,
            payload_bytes: 64,
            spin_us: 50,
            prefix: "x_".into(),
            rendezvous: "/tmp/x".into(),
        }
    }

    #[test]
    fn bad_values_are_refused_with_their_flag() {
        assert!(spec().validate().is_ok());
        let mut s = spec();
        s.rate_hz = -3.0;
        assert_eq!(s.validate(), Err(SpecError::Rate(-3.0)));
        let mut s = spec();
        s.duration_s = f64::NAN;
        assert!(matches!(s.validate(), Err(SpecError::Duration(_))));
        let mut s = spec();
        s.payload_bytes = 0;
        assert_eq!(s.validate(), Err(SpecError::Payload(0)));
        let mut s = spec();
        s.rate_hz = 0.0;
        assert!(s.validate().is_ok());
        assert_eq!(s.period_ns(), 0);
    }

    #[test]
    fn spec_round_trips_through_json() {
        let s = spec();
        let j = serde_json::to_string(&s).unwrap();
        assert!(j.contains("\"uds\"") && j.contains("\"block\""));
        assert_eq!(serde_json::from_str::<LoopSpec>(&j).unwrap(), s);
    }
}
