//! The three transports behind one pair of traits, so that the stage loops, the waiting
//! strategies and the measurements are the same code for all of them. Everything is opened
//! and connected before the first tick; the timed path only sends into buffers that exist.

mod iceoryx;
mod socket;

use crate::spec::{LoopSpec, TransportKind};
use std::time::Duration;
use thiserror::Error;

#[derive(Debug, Error)]
pub enum TransportError {
    #[error("{0}")]
    Setup(String),
    #[error("{what}: {source}")]
    Io {
        what: String,
        #[source]
        source: std::io::Error,
    },
    #[error("timed out after {0:?} waiting for {1}")]
    Rendezvous(Duration, String),
}

/// The three topics of the loop.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Hop {
    Measurement,
    Estimate,
    Command,
}

impl Hop {
    pub const ALL: [Hop; 3] = [Hop::Measurement, Hop::Estimate, Hop::Command];
    pub fn name(self) -> &'static str {
        match self {
            Hop::Measurement => "measurement",
            Hop::Estimate => "estimate",
            Hop::Command => "command",
        }
    }
}

/// Which receiver of a topic: the loop's own stage, or passive subscriber `i`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Receiver {
    Loop,
    Passive(usize),
}

impl Receiver {
    fn index(self) -> usize {
        match self {
            Receiver::Loop => 0,
            Receiver::Passive(i) => i + 1,
        }
    }
}

/// Counters every sender keeps.
#[derive(Debug, Clone, Copy, Default, serde::Serialize, serde::Deserialize)]
pub struct SendStats {
    pub sent: u64,
    /// Deliveries refused because a receiver's queue was full or gone (sockets), or a loan
    /// failed (iceoryx2). Never blocks the sender.
    pub dropped: u64,
}

pub trait Publish {
    /// Builds the message (the sample's bytes, then padding of `fill` bytes up to the
    /// topic's message length) where the transport wants it, straight in shared memory or
    /// in the send buffer, and delivers it to every receiver of the topic.
    fn publish(&mut self, sample: &[u8], fill: u8);
    fn stats(&self) -> SendStats;
}

pub trait Subscribe {
    /// Non-blocking: hands the next whole message to `f`, if there is one.
    fn try_receive(&mut self, f: &mut dyn FnMut(&[u8])) -> Result<bool, TransportError>;
    /// Blocks until a message may be there, at most `timeout`, then tries to receive one.
    fn receive_blocking(
        &mut self,
        timeout: Duration,
        f: &mut dyn FnMut(&[u8]),
    ) -> Result<bool, TransportError>;
    /// Discards pending wake-ups after a non-blocking receive (iceoryx2 keeps its events
    /// apart from its samples; sockets have nothing to do).
    fn consume_wakeups(&mut self) {}
}

/// Opens the sending side of `hop` for this run (all receivers known from the spec).
pub fn publisher(
    spec: &LoopSpec,
    ctx: &mut Context,
    hop: Hop,
    len: usize,
) -> Result<Box<dyn Publish>, TransportError> {
    match spec.transport {
        TransportKind::Iceoryx2 => iceoryx::publisher(spec, ctx.ice()?, hop, len),
        TransportKind::Uds | TransportKind::Udp => socket::publisher(spec, hop, len),
    }
}

/// Opens one receiving side of `hop`. `wakeable` is false for passive subscribers, which
/// poll and must not be woken by every message.
pub fn subscriber(
    spec: &LoopSpec,
    ctx: &mut Context,
    hop: Hop,
    who: Receiver,
    len: usize,
    wakeable: bool,
) -> Result<Box<dyn Subscribe>, TransportError> {
    match spec.transport {
        TransportKind::Iceoryx2 => iceoryx::subscriber(spec, ctx.ice()?, hop, len, wakeable),
        TransportKind::Uds | TransportKind::Udp => socket::subscriber(spec, hop, who, len),
    }
}

/// Per-process transport state (the iceoryx2 node).
#[derive(Default)]
pub struct Context {
    node: Option<iceoryx::Ice>,
    prefix: String,
}

impl Context {
    pub fn new(spec: &LoopSpec) -> Self {
        Self {
            node: None,
            prefix: spec.prefix.clone(),
        }
    }
    fn ice(&mut self) -> Result<&iceoryx::Ice, TransportError> {
        if self.node.is_none() {
            self.node = Some(iceoryx::Ice::new(&self.prefix)?);
        }
        Ok(self.node.as_ref().expect("just set"))
    }
}

/// The iceoryx2 configuration of a run's prefix (for clean-up after the run).
pub fn ice_config(prefix: &str) -> iceoryx2::config::Config {
    iceoryx::config(prefix)
}

/// Marks `what` as ready in the rendezvous directory (written atomically).
pub fn mark_ready(spec: &LoopSpec, what: &str) -> Result<(), TransportError> {
    let p = spec.rendezvous.join(format!("ready.{what}"));
    let tmp = spec.rendezvous.join(format!(".ready.{what}.tmp"));
    std::fs::write(&tmp, b"1")
        .and_then(|_| std::fs::rename(&tmp, &p))
        .map_err(|source| TransportError::Io {
            what: format!("write {}", p.display()),
            source,
        })
}

/// Waits (bounded) until every stage in `what` marked itself ready.
pub fn await_ready(
    spec: &LoopSpec,
    what: &[String],
    timeout: Duration,
) -> Result<(), TransportError> {
    for w in what {
        wait_for_file(&spec.rendezvous.join(format!("ready.{w}")), timeout)?;
    }
    Ok(())
}

fn wait_for_file(p: &std::path::Path, timeout: Duration) -> Result<(), TransportError> {
    let t0 = std::time::Instant::now();
    while !p.exists() {
        if t0.elapsed() > timeout {
            return Err(TransportError::Rendezvous(timeout, p.display().to_string()));
        }
        std::thread::sleep(Duration::from_millis(2));
    }
    Ok(())
}
