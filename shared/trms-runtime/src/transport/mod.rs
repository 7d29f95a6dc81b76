//! The three transports behind one pair of traits, so that the stage loops, the waiting
//! strategies and the measurements are the same code for all of them. The stack's
//! configuration decides the graph (who publishes and who receives each topic) and the QoS,
//! so every process of a stack opens its ports the same way; nothing on the loop's path is
//! discovered or allocated.
//!
//! A message is the sample's bytes followed by padding up to `[stack] payload_bytes` (at
//! least one byte), refilled for every message with a byte derived from the sample's seq, so
//! no transport can get away with a cached buffer and the receiver can check that the last
//! byte arrived with the first.

mod iceoryx;
mod socket;

pub use iceoryx::{cleanup_dead_nodes, foreign_owner, remove_leftovers, TOOL_PORT};

use crate::clock::now_ns;
use std::path::PathBuf;
use std::time::Duration;
use thiserror::Error;
use trms_contract::samples::Sample;
use trms_contract::stack::{StackConfig, Transport};
use trms_contract::summary::SendStats;
use trms_contract::topic::{ServiceId, Topic};

#[derive(Debug, Error)]
pub enum TransportError {
    #[error("{0}")]
    Setup(String),
    #[error("{what}: {cause}")]
    Io { what: String, cause: std::io::Error },
    #[error("{0} is not supported over {1}")]
    Unsupported(&'static str, &'static str),
    #[error("not permitted: the stack's shared memory belongs to uid {owner_uid}, and only that user (or root) may attach to it")]
    NotPermitted { owner_uid: u32 },
}

pub(crate) fn io_err(what: impl Into<String>) -> impl FnOnce(std::io::Error) -> TransportError {
    let what = what.into();
    move |cause| TransportError::Io { what, cause }
}

/// A received message.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Msg<T> {
    Whole(T),
    /// Bytes that are not a whole message of this topic (a cut datagram, stale padding).
    Corrupt,
}

pub trait Publish<T: Sample> {
    /// Builds the message where the transport wants it (the loaned shared-memory slot, or
    /// the send buffer), stamps `published_ns` the moment it is complete, and hands it to
    /// every receiver: a hop measured from that stamp is the transfer alone, not the
    /// building of the message. Never blocks: a delivery that cannot be made now is counted
    /// as failed.
    fn publish(&mut self, sample: &T);
    /// Publishes a message no receiver may miss (the end-of-run marker: without it a
    /// receiver times out instead of ending): a delivery that fails because the receiver is
    /// behind is tried again every millisecond, for at most `within`. May block, so never on
    /// the real-time path. The stats count it as one `publish` would (sockets: once per
    /// receiver, sent or failed); a receiver may get it twice (a retried iceoryx2 send, the
    /// UDP copies), which ends it just the same.
    fn publish_reliably(&mut self, sample: &T, within: Duration);
    fn stats(&self) -> SendStats;
}

/// How long a stage's end-of-run marker waits for a receiver that is behind.
pub const END_OF_RUN_PATIENCE: Duration = Duration::from_secs(1);

pub trait Subscribe<T: Sample> {
    /// Non-blocking: the next message, if there is one.
    fn try_receive(&mut self) -> Result<Option<Msg<T>>, TransportError>;
    /// Blocks until a message arrives, at most `timeout`, and returns it; `None` on timeout
    /// (or a spurious wake-up).
    fn receive_blocking(&mut self, timeout: Duration) -> Result<Option<Msg<T>>, TransportError>;
    /// Whether the publisher has ended the run by a mark outside the messages: the socket
    /// transports leave a file beside the sockets, since UDP drops every copy of the
    /// end-of-run marker that a receiver starved for more than a second cannot take, without
    /// telling the sender. A file-system call: ask only after a silence, and only once
    /// this publisher has been heard (the publisher removes an older mark when it opens).
    /// iceoryx2 loses no marker (see [`Publish::publish_reliably`]): never.
    fn ended_out_of_band(&self) -> bool {
        false
    }
}

/// A loop receiver's own queue: a late sample is a stale sample.
pub const LOOP_BUFFER: usize = 16;

/// Who a process is on the graph. Loop services and extra subscribers are receivers the
/// socket transports know in advance; tools (a monitor, a rogue publisher, `trms inject`)
/// attach over iceoryx2 only.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Endpoint {
    Service(ServiceId),
    /// Passive subscriber `i` of every loop topic (the benchmarks').
    Extra(usize),
    /// A process outside the configured graph.
    Tool(&'static str),
}

impl Endpoint {
    /// The node / receiver name.
    pub fn name(&self) -> String {
        match self {
            Endpoint::Service(s) => s.name().to_string(),
            Endpoint::Extra(i) => format!("extra{i}"),
            Endpoint::Tool(t) => (*t).to_string(),
        }
    }
}

/// How a subscriber waits.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Wake {
    /// The publisher wakes it (it blocks on its input): the loop's own inputs.
    Woken,
    /// Polled, never woken by the publishers (the logger, the observer's view of the
    /// commands, passive subscribers, monitors).
    Polled,
}

/// The receivers of `topic` in a stack configured as `cfg` (the socket transports send to
/// exactly these).
pub fn receivers(cfg: &StackConfig, topic: Topic) -> Vec<Endpoint> {
    let mut v: Vec<Endpoint> = topic
        .loop_receivers()
        .iter()
        .map(|s| Endpoint::Service(*s))
        .collect();
    if cfg.stack.logger {
        v.push(Endpoint::Service(ServiceId::Logger));
    }
    if topic != Topic::Health {
        v.extend((0..cfg.stack.extra_subscribers).map(Endpoint::Extra));
    }
    v
}

/// Bytes of padding after a sample of `sample_len` bytes for a requested message size (at
/// least one: the byte that proves the message arrived whole).
pub fn padding(payload_bytes: usize, sample_len: usize) -> usize {
    payload_bytes.saturating_sub(sample_len).max(1)
}

/// The whole message length of a sample type in this stack.
pub fn message_len<T: Sample>(cfg: &StackConfig) -> usize {
    std::mem::size_of::<T>() + padding(cfg.stack.payload_bytes, std::mem::size_of::<T>())
}

/// The fill byte of the padding of tick `seq`.
#[inline]
pub fn fill_byte(seq: u64) -> u8 {
    (seq as u8) ^ 0xA5
}

/// One process's ports: the iceoryx2 node or the socket directory, opened once at start-up.
pub struct Ports {
    cfg: StackConfig,
    me: Endpoint,
    inner: Inner,
}

enum Inner {
    Ice(iceoryx::Ice),
    Socket(socket::Dir),
}

impl Ports {
    pub fn open(cfg: &StackConfig, me: Endpoint) -> Result<Self, TransportError> {
        let inner = match cfg.stack.transport {
            Transport::Iceoryx2 => Inner::Ice(iceoryx::Ice::new(
                cfg,
                &me.name(),
                matches!(me, Endpoint::Tool(_)),
            )?),
            t => {
                if matches!(me, Endpoint::Tool(_)) {
                    return Err(TransportError::Unsupported(
                        "attaching a tool to a running stack",
                        t.name(),
                    ));
                }
                Inner::Socket(socket::Dir::new(cfg)?)
            }
        };
        Ok(Self {
            cfg: cfg.clone(),
            me,
            inner,
        })
    }

    pub fn config(&self) -> &StackConfig {
        &self.cfg
    }

    pub fn publisher<T: Sample>(&self) -> Result<Box<dyn Publish<T>>, TransportError> {
        match &self.inner {
            Inner::Ice(i) => i.publisher::<T>(&self.cfg),
            Inner::Socket(d) => d.publisher::<T>(&self.cfg),
        }
    }

    /// A subscriber of `T`'s topic keeping up to `buffer` messages.
    pub fn subscriber<T: Sample>(
        &self,
        wake: Wake,
        buffer: usize,
    ) -> Result<Box<dyn Subscribe<T>>, TransportError> {
        match &self.inner {
            Inner::Ice(i) => i.subscriber::<T>(&self.cfg, wake, buffer),
            Inner::Socket(d) => d.subscriber::<T>(&self.cfg, &self.me),
        }
    }

    /// Tells the plant this process's ports are up (sockets: a mark in the socket
    /// directory; iceoryx2 sees the ports themselves).
    pub fn mark_ready(&self) -> Result<(), TransportError> {
        match &self.inner {
            Inner::Ice(_) => Ok(()),
            Inner::Socket(d) => d.mark_ready(&self.me),
        }
    }

    /// Whether every configured receiver of `T`'s topic is there.
    pub fn receivers_present<T: Sample>(&self) -> bool {
        match &self.inner {
            Inner::Ice(i) => i.subscribers::<T>(&self.cfg) >= receivers(&self.cfg, T::TOPIC).len(),
            Inner::Socket(d) => receivers(&self.cfg, T::TOPIC).iter().all(|e| d.is_ready(e)),
        }
    }

    /// Whether the loop's publisher of `T`'s topic is there.
    pub fn publisher_present<T: Sample>(&self) -> bool {
        let Some(p) = T::TOPIC.publisher() else {
            return true;
        };
        match &self.inner {
            Inner::Ice(i) => i.publishers::<T>(&self.cfg) >= 1,
            Inner::Socket(d) => d.is_ready(&Endpoint::Service(p)),
        }
    }

    /// Waits (bounded) until `ready()`, polling every 5 ms and calling `alive` in between;
    /// returns whether it got there.
    pub fn await_peers(
        &self,
        timeout: Duration,
        mut ready: impl FnMut(&Self) -> bool,
        mut alive: impl FnMut(),
    ) -> bool {
        let give_up = now_ns() + timeout.as_nanos() as u64;
        while !ready(self) {
            if now_ns() >= give_up {
                return false;
            }
            alive();
            std::thread::sleep(Duration::from_millis(5));
        }
        true
    }
}

/// What a stack's transport leaves behind once every process of it has exited: iceoryx2's
/// dead nodes and prefixed files, the socket directory. Returns how many entries were removed.
pub fn cleanup(cfg: &StackConfig) -> usize {
    let mut removed = 0;
    if let Ok(ice) = cfg.iceoryx() {
        removed += cleanup_dead_nodes(&ice, Duration::from_millis(500));
        removed += iceoryx::remove_leftovers(&ice);
    }
    if cfg.stack.transport.is_socket() {
        removed += socket::remove_dir(&cfg.stack.socket_dir());
    }
    removed
}

/// How often a socket publisher retries a receiver it cannot reach.
pub fn socket_reconnect_interval() -> Duration {
    socket::RECONNECT
}

/// Where a socket stack meets (for tests and tools).
pub fn socket_dir(cfg: &StackConfig) -> PathBuf {
    cfg.stack.socket_dir()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_graph_follows_the_configuration() {
        let mut cfg = StackConfig::default();
        let names = |cfg: &StackConfig, t| {
            receivers(cfg, t)
                .iter()
                .map(Endpoint::name)
                .collect::<Vec<_>>()
        };
        assert_eq!(names(&cfg, Topic::Command), ["plant", "observer", "logger"]);
        cfg.stack.logger = false;
        cfg.stack.extra_subscribers = 2;
        assert_eq!(
            names(&cfg, Topic::Measurement),
            ["observer", "extra0", "extra1"]
        );
        assert!(names(&cfg, Topic::Health).is_empty());
    }

    #[test]
    fn a_message_is_never_smaller_than_its_sample_plus_one_byte() {
        assert_eq!(padding(0, 128), 1);
        assert_eq!(padding(64, 128), 1);
        assert_eq!(padding(4096, 128), 4096 - 128);
    }
}
