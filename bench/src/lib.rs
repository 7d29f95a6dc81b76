//! Latency benchmarking of the control loop: the stack's own services (plant -> observer ->
//! controller -> plant, separate processes) configured over iceoryx2, Unix domain sockets or
//! UDP with four waiting strategies, measured against the raw timer of the same minutes.
//! `trms bench loop` runs one variant, `trms bench matrix` all of them (see docs/latency.md).
//! There is no second loop here: a benchmark run is a configuration of the stack.

pub mod driver;
pub mod pingpong;
pub mod report;
pub mod roles;
pub mod spec;
