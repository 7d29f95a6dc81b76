//! How a stage of the TRMS stack lives, for the services and the benchmarks alike.
//!
//! - [`transport`]: one abstraction over iceoryx2, Unix datagram sockets and UDP, opened
//!   from the stack's configuration ([`transport::Ports`]);
//! - [`waiter`]: the four waiting strategies (block, spin, hybrid, timed);
//! - [`stage`]: the one loop of the downstream stages; [`silence`]: when they give up on a
//!   silent upstream;
//! - [`latency`]: the pre-allocated latency histograms;
//! - [`clock`]: the monotonic clock and absolute-time sleeps;
//! - [`health`]: periodic health reports; [`heartbeat`]: systemd readiness and watchdog;
//! - [`rt`]: real-time setup of a loop thread; [`supervision`]: the restart policy;
//! - [`service`]: what every service binary shares at its edge.

pub mod clock;
pub mod health;
pub mod heartbeat;
pub mod latency;
pub mod rt;
pub mod service;
pub mod silence;
pub mod stage;
pub mod supervision;
pub mod transport;
pub mod waiter;
