//! iceoryx2: one publish-subscribe service of byte slices per topic (the message is built in
//! the loaned shared-memory slot and never copied), paired with an event service that wakes
//! the loop's receiver. Passive subscribers have no listener, so a publisher never wakes them.

use super::{Hop, Publish, SendStats, Subscribe, TransportError};
use crate::spec::LoopSpec;
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use std::time::Duration;

type S = ipc::Service;
type PubSubFactory = iceoryx2::service::port_factory::publish_subscribe::PortFactory<S, [u8], ()>;
type EventFactory = iceoryx2::service::port_factory::event::PortFactory<S>;

pub struct Ice {
    node: Node<S>,
}

pub fn config(prefix: &str) -> iceoryx2::config::Config {
    let mut c = iceoryx2::config::Config::default();
    if let Ok(p) = FileName::new(prefix.as_bytes()) {
        c.global.prefix = p;
    }
    c
}

fn e(what: &str, x: impl std::fmt::Debug) -> TransportError {
    TransportError::Setup(format!("iceoryx2 {what}: {x:?}"))
}

/// Samples a subscriber may queue: enough for a passive subscriber polling every
/// millisecond at the highest matrix rate, without ever back-pressuring the publisher.
const BUFFER: usize = 16;

impl Ice {
    pub fn new(prefix: &str) -> Result<Self, TransportError> {
        let cfg = config(prefix);
        let node = NodeBuilder::new()
            .config(&cfg)
            .signal_handling_mode(SignalHandlingMode::Disabled)
            .create::<S>()
            .map_err(|x| e("node", x))?;
        Ok(Self { node })
    }

    fn services(
        &self,
        spec: &LoopSpec,
        hop: Hop,
    ) -> Result<(PubSubFactory, EventFactory), TransportError> {
        let name: ServiceName = format!("bench/{}", hop.name())
            .as_str()
            .try_into()
            .map_err(|x| e("service name", x))?;
        let subs = spec.extra_subscribers + 1;
        let ps = self
            .node
            .service_builder(&name)
            .publish_subscribe::<[u8]>()
            .subscriber_max_buffer_size(BUFFER)
            .history_size(0)
            .enable_safe_overflow(true)
            .max_publishers(1)
            .max_subscribers(subs)
            .max_nodes(subs + 2)
            .open_or_create()
            .map_err(|x| e("publish-subscribe service", x))?;
        let ev = self
            .node
            .service_builder(&name)
            .event()
            .max_notifiers(1)
            .max_listeners(1)
            .max_nodes(subs + 2)
            .open_or_create()
            .map_err(|x| e("event service", x))?;
        Ok((ps, ev))
    }
}

struct IcePub {
    p: Publisher<S, [u8], ()>,
    n: Notifier<S>,
    len: usize,
    stats: SendStats,
}

impl Publish for IcePub {
    #[inline]
    fn publish(&mut self, sample: &[u8], fill: u8) {
        match self.p.loan_slice_uninit(self.len) {
            Ok(mut s) => {
                crate::wire::write_uninit(s.payload_mut(), sample, fill);
                // SAFETY: write_uninit initialised every byte of the slot.
                let s = unsafe { s.assume_init() };
                if s.send().is_ok() {
                    self.stats.sent += 1;
                } else {
                    self.stats.dropped += 1;
                }
            }
            Err(_) => self.stats.dropped += 1,
        }
        let _ = self.n.notify();
    }
    fn stats(&self) -> SendStats {
        self.stats
    }
}

pub fn publisher(
    spec: &LoopSpec,
    ice: &Ice,
    hop: Hop,
    len: usize,
) -> Result<Box<dyn Publish>, TransportError> {
    let (ps, ev) = ice.services(spec, hop)?;
    let p = ps
        .publisher_builder()
        .initial_max_slice_len(len)
        .create()
        .map_err(|x| e("publisher", x))?;
    let n = ev
        .notifier_builder()
        .create()
        .map_err(|x| e("notifier", x))?;
    Ok(Box::new(IcePub {
        p,
        n,
        len,
        stats: SendStats::default(),
    }))
}

struct IceSub {
    s: Subscriber<S, [u8], ()>,
    l: Option<Listener<S>>,
}

impl Subscribe for IceSub {
    #[inline]
    fn try_receive(&mut self, f: &mut dyn FnMut(&[u8])) -> Result<bool, TransportError> {
        match self.s.receive() {
            Ok(Some(sample)) => {
                f(sample.payload());
                Ok(true)
            }
            Ok(None) => Ok(false),
            Err(x) => Err(e("receive", x)),
        }
    }
    fn receive_blocking(
        &mut self,
        timeout: Duration,
        f: &mut dyn FnMut(&[u8]),
    ) -> Result<bool, TransportError> {
        if self.try_receive(f)? {
            return Ok(true);
        }
        match &self.l {
            Some(l) => {
                let _ = l.timed_wait(|_| {}, timeout);
            }
            None => std::thread::sleep(timeout),
        }
        self.try_receive(f)
    }
    fn consume_wakeups(&mut self) {
        if let Some(l) = &self.l {
            let _ = l.try_wait(|_| {});
        }
    }
}

pub fn subscriber(
    spec: &LoopSpec,
    ice: &Ice,
    hop: Hop,
    _len: usize,
    wakeable: bool,
) -> Result<Box<dyn Subscribe>, TransportError> {
    let (ps, ev) = ice.services(spec, hop)?;
    let s = ps
        .subscriber_builder()
        .buffer_size(BUFFER)
        .create()
        .map_err(|x| e("subscriber", x))?;
    let l = if wakeable {
        Some(
            ev.listener_builder()
                .create()
                .map_err(|x| e("listener", x))?,
        )
    } else {
        None
    };
    Ok(Box::new(IceSub { s, l }))
}
