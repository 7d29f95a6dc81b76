//! The read-only view of a running TRMS stack, shared by `trms monitor`, the zenoh bridge
//! (`trms-bridge`) and `trms monitor --zenoh`:
//!
//! - [`attach`]: find a stack (run directory or configuration) and attach like the logger;
//! - [`watch`]: the model fed by the samples, which builds the
//!   [`Snapshot`](trms_contract::monitor::Snapshot);
//! - [`window`]: rolling and since-start latency percentiles;
//! - [`safe`]: the safe state and its episodes as the samples show them;
//! - [`board`]: each service's health and restarts;
//! - [`chart`]: the charts' points;
//! - [`link`]: zenoh sessions and the bridge's wire formats; [`remote`]: a stack seen
//!   through a bridge.

pub mod attach;
pub mod board;
pub mod chart;
pub mod link;
pub mod remote;
pub mod safe;
pub mod watch;
pub mod window;

/// Folds a message's lines into one (zenoh's errors may span several).
pub fn one_line(s: &str) -> String {
    trms_runtime::service::one_line(s)
}
