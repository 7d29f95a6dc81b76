//! What one benchmark run measures: decided before any process starts and written into the
//! stack configuration every process reads, so that all of them agree on the graph
//! (copper-rs's static-first rule: nothing is discovered on the timed path). A benchmark run
//! is the stack itself — the same services, stages and samples — configured without a logger,
//! with the chosen transport, waiting strategy, payload and passive subscribers.

use serde::{Deserialize, Serialize};
use std::path::Path;
use thiserror::Error;
use trms_contract::stack::{Mode, StackConfig, Transport, Wait, MAX_EXTRA_SUBSCRIBERS};

/// Largest message the benchmark sends.
pub const MAX_PAYLOAD_BYTES: usize = trms_contract::stack::MAX_PAYLOAD_BYTES;
/// Highest loop rate accepted (the loop needs a few tens of microseconds per cycle here).
pub const MAX_RATE_HZ: f64 = 20_000.0;

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct LoopSpec {
    pub transport: Transport,
    pub wait: Wait,
    /// Loop rate; 0 runs back-to-back (lockstep: each tick starts when the previous
    /// command arrived), for `duration_s` of simulated time at the core's 1 kHz.
    pub rate_hz: f64,
    pub duration_s: f64,
    /// Passive subscribers (separate processes) on each of the three loop topics.
    pub extra_subscribers: usize,
    /// Requested message size; a message is never smaller than its sample plus one byte.
    pub payload_bytes: usize,
    /// Busy-poll budget of the hybrid strategy, us.
    pub spin_us: u64,
    /// SCHED_FIFO priority of the loop threads (0: SCHED_OTHER).
    pub rt_priority: u8,
}

#[derive(Debug, Error, PartialEq)]
pub enum SpecError {
    #[error("--rate must be 0 (back-to-back) or between 1 and {MAX_RATE_HZ} Hz, got {0}")]
    Rate(f64),
    #[error("--duration must be positive, finite and at most 3600 s, got {0}")]
    Duration(f64),
    #[error("--payload must be between 1 and {MAX_PAYLOAD_BYTES} bytes, got {0}")]
    Payload(usize),
    #[error("--extra-subscribers must be at most {MAX_EXTRA_SUBSCRIBERS}, got {0}")]
    Subscribers(usize),
    #[error("--spin-us must be at most 1000, got {0}")]
    Spin(u64),
    #[error("--rt-priority must be at most 99, got {0}")]
    Priority(u8),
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
        if self.extra_subscribers > MAX_EXTRA_SUBSCRIBERS {
            return Err(SpecError::Subscribers(self.extra_subscribers));
        }
        if self.spin_us > 1000 {
            return Err(SpecError::Spin(self.spin_us));
        }
        if self.rt_priority > 99 {
            return Err(SpecError::Priority(self.rt_priority));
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

    /// One label for tables and plot legends.
    pub fn label(&self) -> String {
        format!("{}/{}", self.transport.name(), self.wait.name())
    }

    /// The stack configuration of this run: the defaults, with this run's transport, waits,
    /// rate, payload and subscribers, no logger, and its own instance, prefix and directory.
    pub fn stack_config(&self, tag: &str, dir: &Path) -> StackConfig {
        let mut c = StackConfig::default();
        let s = &mut c.stack;
        s.instance = format!("bench{tag}");
        s.iceoryx_prefix = format!("trmsb{tag}_");
        s.transport = self.transport;
        s.wait = self.wait;
        s.spin_us = self.spin_us;
        s.payload_bytes = self.payload_bytes;
        s.logger = false;
        s.extra_subscribers = self.extra_subscribers;
        s.rt_priority = self.rt_priority;
        s.log_dir = dir.to_string_lossy().into_owned();
        s.socket_dir = dir.join("s").to_string_lossy().into_owned();
        s.wait_for_peers_ms = 20_000;
        if self.rate_hz > 0.0 {
            s.mode = Mode::Realtime;
            c.core.loop_.rate_hz = self.rate_hz;
            // A deadline miss is a command that did not arrive within the period.
            s.deadlines_us.e2e = (self.period_ns() / 1000).max(1);
        } else {
            s.mode = Mode::Lockstep;
        }
        c
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spec() -> LoopSpec {
        LoopSpec {
            transport: Transport::Uds,
            wait: Wait::Block,
            rate_hz: 1000.0,
            duration_s: 1.0,
            extra_subscribers: 0,
            payload_bytes: 64,
            spin_us: 50,
            rt_priority: 0,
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
    fn the_run_is_a_stack_configuration_that_validates() {
        let dir = Path::new("/tmp/trmsb.1.2");
        let mut s = spec();
        s.extra_subscribers = 3;
        let c = s.stack_config("1x2", dir);
        c.validate().unwrap();
        assert!(!c.stack.logger);
        assert_eq!(c.stack.extra_subscribers, 3);
        assert_eq!(c.stack.deadlines_us.e2e, 1000);
        s.rate_hz = 0.0;
        assert_eq!(s.stack_config("x", dir).stack.mode, Mode::Lockstep);
        // Round trip through the file every process reads.
        let back = StackConfig::from_toml_str(&c.to_toml_string()).unwrap();
        assert_eq!(back.stack, c.stack);
    }
}
