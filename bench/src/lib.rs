//! Latency benchmarking of the control loop: the same three-hop pipeline (plant -> observer
//! -> controller -> plant) as separate processes over iceoryx2, Unix domain sockets or UDP,
//! with four waiting strategies, measured against the raw timer of the same minutes.
//! `trms bench loop` runs one variant, `trms bench matrix` all of them (see the README).

pub mod driver;
pub mod report;
pub mod spec;
pub mod stages;
pub mod transport;
pub mod waiting;
pub mod wire;
