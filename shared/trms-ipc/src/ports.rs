//! Service names and the one place where services are opened.
//!
//! A Subscriber cannot be attached to a WaitSet in iceoryx2 0.10, so every publish-subscribe
//! service has an event service of the same name: publish, then notify; wait on the listener,
//! then drain the subscriber. Every process opens its services through [`open`], so QoS
//! (buffer sizes, history, overflow) always match.

use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::event::PortFactory as EventFactory;
use iceoryx2::service::port_factory::publish_subscribe::PortFactory as PubSubFactory;
use std::fmt::Debug;
use thiserror::Error;

pub type S = ipc::Service;

/// A publisher with the notifier that wakes its subscribers.
pub type Tx<T> = (Publisher<S, T, ()>, Notifier<S>);
/// A subscriber with the listener it waits on.
pub type Rx<T> = (Subscriber<S, T, ()>, Listener<S>);

/// The topics of one stack instance.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Topic {
    Measurement,
    Estimate,
    Command,
    Health,
}

impl Topic {
    pub fn name(&self) -> &'static str {
        match self {
            Topic::Measurement => "measurement",
            Topic::Estimate => "estimate",
            Topic::Command => "command",
            Topic::Health => "health",
        }
    }
}

#[derive(Debug, Error)]
pub enum PortError {
    #[error("iceoryx2 {what} `{name}`: {detail}")]
    Iceoryx {
        what: &'static str,
        name: String,
        detail: String,
    },
}

fn err(what: &'static str, name: &str, e: impl Debug) -> PortError {
    PortError::Iceoryx {
        what,
        name: name.to_string(),
        detail: format!("{e:?}"),
    }
}

/// Subscriber buffer: the logger may fall this far behind before samples are dropped (never
/// back-pressure: the publisher overwrites the oldest).
pub const SUBSCRIBER_BUFFER: usize = 1024;

/// A publish-subscribe service and its paired event service.
pub struct Channel<T: Debug + ZeroCopySend + 'static> {
    pub name: String,
    pub pubsub: PubSubFactory<S, T, ()>,
    pub event: EventFactory<S>,
}

/// Opens (or creates) the topic's services under `instance`.
pub fn open<T: Debug + ZeroCopySend + 'static>(
    node: &Node<S>,
    instance: &str,
    topic: Topic,
) -> Result<Channel<T>, PortError> {
    let name = format!("{instance}/{}", topic.name());
    let sname: ServiceName = name
        .as_str()
        .try_into()
        .map_err(|e| err("service name", &name, e))?;
    let pubsub = node
        .service_builder(&sname)
        .publish_subscribe::<T>()
        .subscriber_max_buffer_size(SUBSCRIBER_BUFFER)
        // Health reports are kept (8 per publisher) for subscribers that join late, such as
        // a restarted logger; the loop's topics keep none (a late sample is a stale sample).
        .history_size(if topic == Topic::Health { 8 } else { 0 })
        .enable_safe_overflow(true)
        .max_publishers(4)
        .max_subscribers(16)
        .max_nodes(20)
        .open_or_create()
        .map_err(|e| err("publish-subscribe service", &name, e))?;
    let event = node
        .service_builder(&sname)
        .event()
        .max_notifiers(8)
        .max_listeners(16)
        .max_nodes(20)
        .open_or_create()
        .map_err(|e| err("event service", &name, e))?;
    Ok(Channel {
        name,
        pubsub,
        event,
    })
}

impl<T: Debug + ZeroCopySend + Copy + 'static> Channel<T> {
    pub fn publisher(&self) -> Result<Tx<T>, PortError> {
        Ok((
            self.pubsub
                .publisher_builder()
                .create()
                .map_err(|e| err("publisher", &self.name, e))?,
            self.event
                .notifier_builder()
                .create()
                .map_err(|e| err("notifier", &self.name, e))?,
        ))
    }
    /// `buffer` samples are kept per subscriber (at most [`SUBSCRIBER_BUFFER`]).
    pub fn subscriber(&self, buffer: usize) -> Result<Rx<T>, PortError> {
        Ok((
            self.pubsub
                .subscriber_builder()
                .buffer_size(buffer.clamp(1, SUBSCRIBER_BUFFER))
                .create()
                .map_err(|e| err("subscriber", &self.name, e))?,
            self.event
                .listener_builder()
                .create()
                .map_err(|e| err("listener", &self.name, e))?,
        ))
    }
}

/// Sends one sample (copied into a loaned slot: the samples are a few hundred bytes) and
/// wakes the listeners. A notify error (e.g. a missed event deadline) never stops the loop.
#[inline]
pub fn send<T: Debug + ZeroCopySend + Copy + 'static>(
    p: &Publisher<S, T, ()>,
    n: &Notifier<S>,
    value: T,
) -> bool {
    let ok = match p.loan_uninit() {
        Ok(s) => s.write_payload(value).send().is_ok(),
        Err(_) => false,
    };
    let _ = n.notify();
    ok
}

/// Creates this process's node with the stack's iceoryx2 configuration (its own prefix and
/// root path: never the global singleton).
pub fn node(cfg: &Config, name: &str) -> Result<Node<S>, PortError> {
    let nname: NodeName = name.try_into().map_err(|e| err("node name", name, e))?;
    NodeBuilder::new()
        .name(&nname)
        .config(cfg)
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<S>()
        .map_err(|e| err("node", name, e))
}

/// Removes what dead nodes of this configuration left behind (shared memory, node and service
/// files), waiting up to `timeout` for their locks. Used after a run and after kill tests.
pub fn cleanup(cfg: &Config, timeout: std::time::Duration) -> Result<(u64, u64), PortError> {
    let n = node(cfg, "cleanup")?;
    let s = n.blocking_cleanup_dead_nodes(timeout);
    Ok((s.cleanups, s.failed_cleanups))
}

/// After every process of a run has exited: removes whatever still carries the run's unique
/// prefix (iceoryx2 keeps a per-prefix management segment in /dev/shm), so a run leaves
/// nothing behind. Returns how many entries were removed.
pub fn remove_run_leftovers(cfg: &Config) -> usize {
    let prefix = cfg.global.prefix.to_string();
    if prefix.is_empty() {
        return 0;
    }
    let mut removed = 0;
    let root = std::path::PathBuf::from(cfg.global.root_path().to_string());
    for dir in [
        std::path::PathBuf::from("/dev/shm"),
        root.clone(),
        root.join("services"),
        root.join("nodes"),
    ] {
        let Ok(rd) = std::fs::read_dir(&dir) else {
            continue;
        };
        for e in rd.flatten() {
            let name = e.file_name().to_string_lossy().into_owned();
            if name.starts_with(&prefix) && std::fs::remove_file(e.path()).is_ok() {
                removed += 1;
            }
        }
    }
    // A node killed before it could clean up leaves a directory named by its id (not by the
    // prefix) holding prefixed files: remove those, and the directory once it is empty.
    if let Ok(rd) = std::fs::read_dir(root.join("nodes")) {
        for d in rd.flatten().filter(|d| d.path().is_dir()) {
            let Ok(files) = std::fs::read_dir(d.path()) else {
                continue;
            };
            let mut ours = false;
            for f in files.flatten() {
                if f.file_name().to_string_lossy().starts_with(&prefix) {
                    ours = true;
                    if std::fs::remove_file(f.path()).is_ok() {
                        removed += 1;
                    }
                }
            }
            if ours {
                let _ = std::fs::remove_dir(d.path());
            }
        }
    }
    removed
}

/// Waits until `sub` probably has a sample, at most `timeout`, by the configured strategy;
/// listener events are always consumed so they never pile up.
pub fn wait_input<T: Debug + ZeroCopySend + 'static>(
    rx: &Rx<T>,
    wait: crate::stack::Wait,
    spin_us: u64,
    timeout: std::time::Duration,
) {
    use crate::stack::Wait;
    use crate::timing::now_ns;
    let (sub, lis) = rx;
    let spin_until = |ns: u64| {
        let end = now_ns() + ns;
        while !sub.has_samples().unwrap_or(true) && now_ns() < end {
            std::hint::spin_loop();
        }
    };
    match wait {
        Wait::Block => {
            let _ = lis.timed_wait(|_| {}, timeout);
        }
        Wait::Spin => {
            spin_until(timeout.as_nanos() as u64);
            let _ = lis.try_wait(|_| {});
        }
        Wait::Hybrid => {
            spin_until(spin_us * 1000);
            if sub.has_samples().unwrap_or(true) {
                let _ = lis.try_wait(|_| {});
            } else {
                let _ = lis.timed_wait(|_| {}, timeout);
            }
        }
    }
}

/// Publishes a [`HealthV1`](crate::samples::HealthV1) once per period from a service's loop.
pub struct HealthReporter {
    tx: Tx<crate::samples::HealthV1>,
    service: u32,
    period_ns: u64,
    next_ns: u64,
    count: u64,
}

impl HealthReporter {
    pub fn new(node: &Node<S>, instance: &str, service: u32) -> Result<Self, PortError> {
        let tx = open::<crate::samples::HealthV1>(node, instance, Topic::Health)?.publisher()?;
        Ok(Self {
            tx,
            service,
            period_ns: 1_000_000_000,
            next_ns: 0,
            count: 0,
        })
    }

    /// Call from the loop; sends only when a period has passed.
    #[inline]
    pub fn tick(&mut self, processed: u64, last_seq: u64, deadline_misses: u64, missing: u64) {
        let now = crate::timing::now_ns();
        if now < self.next_ns {
            return;
        }
        self.next_ns = now + self.period_ns;
        let h = crate::samples::HealthV1 {
            stamp: crate::samples::Stamp {
                seq: self.count,
                scheduled_ns: now,
                published_ns: now,
            },
            service: self.service,
            pid: std::process::id(),
            processed,
            last_seq,
            deadline_misses,
            missing,
        };
        self.count += 1;
        send(&self.tx.0, &self.tx.1, h);
    }
}
