//! The contract of the TRMS stack: everything that crosses a process boundary, defined once.
//!
//! - [`samples`]: the fixed-size `#[repr(C)]` samples, versioned in their type names, and the
//!   [`Sample`](samples::Sample) trait every transport and the log see them through;
//! - [`topic`]: the topics of a stack and the services that make it up;
//! - [`stack`]: the stack's TOML configuration (the core's run configuration plus `[stack]`,
//!   `[rig]` and `[bridge]`);
//! - [`rig`]: its `[rig]` section, the plant's hardware (simulator or a comedi DAQ board);
//! - [`bridge`]: its `[bridge]` section, the optional zenoh bridge, and the bridge's key space;
//! - [`monitor`]: the monitor's snapshot of a running stack (local, bridged, remote);
//! - [`summary`]: one typed summary per service, as written into the run directory;
//! - [`run`]: the typed summary of a whole run (`trms run`);
//! - [`binlog`]: the binary sample log (`samples.bin`);
//! - [`checkpoint`]: the plant's checkpoint file, what a restarted plant resumes from.
//!
//! Data flows one way: `trms-core` <- contract <- runtime <- services and benchmarks.

pub mod binlog;
pub mod bridge;
pub mod checkpoint;
pub mod monitor;
pub mod rig;
pub mod run;
pub mod samples;
pub mod stack;
pub mod summary;
pub mod topic;

pub use samples::{CommandV2, EstimateV2, HealthV1, MeasurementV2, Sample, Stamp, END_OF_RUN};
pub use stack::{Mode, StackConfig, Transport, Wait};
pub use topic::{ServiceId, Topic};
