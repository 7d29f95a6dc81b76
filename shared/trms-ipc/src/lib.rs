//! The IPC contract of the TRMS stack, shared by every service.
//!
//! - [`samples`]: the fixed-size `#[repr(C)]` samples, defined once, versioned in their names;
//! - [`ports`]: service names under an instance prefix, and the one function that opens a
//!   publish-subscribe service together with its paired event service, so QoS always matches;
//! - [`stack`]: the stack's TOML configuration (the core's run configuration plus `[stack]`);
//! - [`timing`]: absolute-time ticks, the monotonic clock, latency histograms;
//! - [`rt`]: real-time setup of the loop thread (priority, memory locking, timer slack);
//! - [`notify`]: systemd readiness and a watchdog that only pings while the loop progresses.

pub mod binlog;
pub mod cli;
pub mod notify;
pub mod ports;
pub mod rt;
pub mod samples;
pub mod stack;
pub mod stage;
pub mod timing;
