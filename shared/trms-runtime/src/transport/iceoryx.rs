//! iceoryx2: one publish-subscribe service per topic whose user header is the sample itself
//! (typed, so its versioned type name must match for two processes to connect) and whose
//! payload is the padding slice; the message is built in the loaned shared-memory slot and
//! read in place. Each service is paired with an event service of the same name (a
//! Subscriber cannot be attached to a WaitSet in iceoryx2 0.10): publish, then notify.
//!
//! A notification is a datagram on the listener's socket, i.e. a system call and a wake-up
//! on the receiver's core. iceoryx2 sends none while an earlier one is still unconsumed, so
//! a receiver that found its sample by polling leaves the notification pending: the next
//! notifications then cost the publisher an atomic compare-exchange, and only a receiver
//! that goes to block consumes it (one spurious return) and gets woken for real again.

use super::{fill_byte, padding, Msg, Publish, Subscribe, TransportError, Wake, LOOP_BUFFER};
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::event::PortFactory as EventFactory;
use iceoryx2::service::port_factory::publish_subscribe::PortFactory as PubSubFactory;
use std::time::Duration;
use trms_contract::samples::Sample;
use trms_contract::stack::StackConfig;
use trms_contract::summary::SendStats;
use trms_contract::topic::Topic;

type S = ipc::Service;

fn e(what: &str, name: &str, x: impl std::fmt::Debug) -> TransportError {
    TransportError::Setup(format!("iceoryx2 {what} `{name}`: {x:?}"))
}

/// The QoS of a stack's services, the same in every process (they read the same config).
struct Qos {
    subscriber_max_buffer: usize,
    max_subscribers: usize,
}

/// Processes outside the configured graph that may subscribe at once (monitors, a bridge,
/// a rogue publisher following the measurements, replay tools).
const TOOL_SLOTS: usize = 6;

impl Qos {
    fn of<T: Sample>(cfg: &StackConfig) -> Self {
        let msg = super::message_len::<T>(cfg);
        Self {
            // The logger polls every 10 ms and may fall a second behind at 1 kHz before it
            // loses samples; with large benchmark payloads the shared memory this reserves
            // (subscribers x buffer x message) is bounded to about 1 MiB per subscriber.
            subscriber_max_buffer: ((1 << 20) / msg).clamp(LOOP_BUFFER, 1024),
            max_subscribers: 2 + 1 + cfg.stack.extra_subscribers + TOOL_SLOTS,
        }
    }
}

pub struct Ice {
    node: Node<S>,
    /// A process outside the configured graph: its ports carry [`TOOL_PORT`] as their name.
    tool: bool,
}

/// The port name of every publisher and subscriber of a tool (a monitor, the bridge, a rogue
/// publisher): the plant's start-up wiring counts only the others, so a tool that attaches
/// early never stands in for a loop receiver or for the controller.
pub const TOOL_PORT: &str = "tool";

fn port_name(tool: bool) -> PortName {
    if tool {
        // A short constant name: always valid.
        PortName::new(TOOL_PORT).unwrap_or_else(|_| PortName::new_empty())
    } else {
        PortName::new_empty()
    }
}

/// A topic's publish-subscribe service and its paired event service.
struct Services<T: Sample> {
    ps: PubSubFactory<S, [u8], T>,
    ev: EventFactory<S>,
    name: String,
}

impl Ice {
    pub fn new(cfg: &StackConfig, name: &str, tool: bool) -> Result<Self, TransportError> {
        let ice = cfg
            .iceoryx()
            .map_err(|x| TransportError::Setup(x.to_string()))?;
        // iceoryx2 warns (with a page of debug output) about every dead node it cleans up,
        // which a stack that restarts its services does routinely: errors only, unless
        // IOX2_LOG_LEVEL asks for more.
        set_log_level_from_env_or(LogLevel::Error);
        if let Some(owner_uid) = foreign_owner(&ice) {
            return Err(TransportError::NotPermitted { owner_uid });
        }
        Ok(Self {
            node: node(&ice, name)?,
            tool,
        })
    }

    fn services<T: Sample>(&self, cfg: &StackConfig) -> Result<Services<T>, TransportError> {
        let topic = T::TOPIC;
        let name = format!("{}/{}", cfg.stack.instance, topic.name());
        let sname: ServiceName = name
            .as_str()
            .try_into()
            .map_err(|x| e("service name", &name, x))?;
        let q = Qos::of::<T>(cfg);
        // A service opened after this node was made may have been left half-made since.
        remove_abandoned_segments(self.node.config());
        let ps = self
            .node
            .service_builder(&sname)
            .publish_subscribe::<[u8]>()
            .user_header::<T>()
            .subscriber_max_buffer_size(q.subscriber_max_buffer)
            // Health reports are kept (8 per publisher) for subscribers that join late, such
            // as a restarted logger; the loop's topics keep none (a late sample is stale).
            .history_size(if topic == Topic::Health { 8 } else { 0 })
            .enable_safe_overflow(true)
            // Health: every service (the bridge too) and a tool; the loop's topics: their
            // publisher, a restarted one overlapping it, and tools.
            .max_publishers(8)
            .max_subscribers(q.max_subscribers)
            .max_nodes(q.max_subscribers + 8)
            .open_or_create()
            .map_err(|x| e("publish-subscribe service", &name, x))?;
        let ev = self
            .node
            .service_builder(&sname)
            .event()
            .max_notifiers(8)
            .max_listeners(8)
            .max_nodes(q.max_subscribers + 8)
            .open_or_create()
            .map_err(|x| e("event service", &name, x))?;
        Ok(Services { ps, ev, name })
    }

    pub fn publisher<T: Sample>(
        &self,
        cfg: &StackConfig,
    ) -> Result<Box<dyn Publish<T>>, TransportError> {
        let Services { ps, ev, name } = self.services::<T>(cfg)?;
        let pad = padding(cfg.stack.payload_bytes, std::mem::size_of::<T>());
        let p = ps
            .publisher_builder()
            .name(&port_name(self.tool))
            .initial_max_slice_len(pad)
            .create()
            .map_err(|x| e("publisher", &name, x))?;
        let n = ev
            .notifier_builder()
            .create()
            .map_err(|x| e("notifier", &name, x))?;
        Ok(Box::new(IcePub {
            p,
            n,
            pad,
            stats: SendStats::default(),
        }))
    }

    pub fn subscriber<T: Sample>(
        &self,
        cfg: &StackConfig,
        wake: Wake,
        buffer: usize,
    ) -> Result<Box<dyn Subscribe<T>>, TransportError> {
        let Services { ps, ev, name } = self.services::<T>(cfg)?;
        let q = Qos::of::<T>(cfg);
        let s = ps
            .subscriber_builder()
            .name(&port_name(self.tool))
            .buffer_size(buffer.clamp(1, q.subscriber_max_buffer))
            .create()
            .map_err(|x| e("subscriber", &name, x))?;
        // Only a subscriber that blocks has a listener: every notify reaches every listener.
        let l = match wake {
            Wake::Woken => Some(
                ev.listener_builder()
                    .create()
                    .map_err(|x| e("listener", &name, x))?,
            ),
            Wake::Polled => None,
        };
        Ok(Box::new(IceSub {
            s,
            l,
            pad: padding(cfg.stack.payload_bytes, std::mem::size_of::<T>()),
        }))
    }

    /// Subscribers of `T`'s topic now, tools not counted (0 when the service cannot be
    /// opened).
    pub fn subscribers<T: Sample>(&self, cfg: &StackConfig) -> usize {
        let mut n = 0;
        if let Ok(s) = self.services::<T>(cfg) {
            s.ps.dynamic_config().list_subscribers(|d| {
                n += usize::from(d.subscriber_name.as_str() != TOOL_PORT);
                CallbackProgression::Continue
            });
        }
        n
    }

    /// Publishers of `T`'s topic now, tools not counted.
    pub fn publishers<T: Sample>(&self, cfg: &StackConfig) -> usize {
        let mut n = 0;
        if let Ok(s) = self.services::<T>(cfg) {
            s.ps.dynamic_config().list_publishers(|d| {
                n += usize::from(d.publisher_name.as_str() != TOOL_PORT);
                CallbackProgression::Continue
            });
        }
        n
    }
}

struct IcePub<T: Sample> {
    p: Publisher<S, [u8], T>,
    n: Notifier<S>,
    pad: usize,
    stats: SendStats,
}

impl<T: Sample> IcePub<T> {
    /// Loans a slot, writes `sample` into it (stamped when complete) and sends it; whether
    /// that worked. A subscriber's full buffer is no failure (safe overflow drops its
    /// oldest); a failed loan (every slot still held) is.
    fn send(&mut self, sample: &T) -> bool {
        let Ok(mut m) = self.p.loan_slice_uninit(self.pad) else {
            return false;
        };
        let fill = fill_byte(sample.stamp().seq);
        for b in m.payload_mut() {
            b.write(fill);
        }
        let h = m.user_header_mut();
        *h = *sample;
        h.stamp_mut().published_ns = crate::clock::now_ns();
        // SAFETY: every byte of the payload slice was written just above.
        let m = unsafe { m.assume_init() };
        m.send().is_ok()
    }
}

impl<T: Sample> Publish<T> for IcePub<T> {
    #[inline]
    fn publish(&mut self, sample: &T) {
        if self.send(sample) {
            self.stats.sent += 1;
        } else {
            self.stats.failed += 1;
        }
        // A missed event deadline (if one is configured) still delivers: never fatal.
        let _ = self.n.notify();
    }

    fn publish_reliably(&mut self, sample: &T, within: Duration) {
        let give_up = crate::clock::now_ns() + within.as_nanos() as u64;
        while !self.send(sample) {
            if crate::clock::now_ns() >= give_up {
                self.stats.failed += 1;
                let _ = self.n.notify();
                return;
            }
            std::thread::sleep(Duration::from_millis(1));
        }
        self.stats.sent += 1;
        let _ = self.n.notify();
    }
    fn stats(&self) -> SendStats {
        self.stats
    }
}

struct IceSub<T: Sample> {
    s: Subscriber<S, [u8], T>,
    l: Option<Listener<S>>,
    pad: usize,
}

impl<T: Sample> Subscribe<T> for IceSub<T> {
    #[inline]
    fn try_receive(&mut self) -> Result<Option<Msg<T>>, TransportError> {
        match self.s.receive() {
            Ok(Some(sample)) => {
                let h = *sample.user_header();
                let p = sample.payload();
                let whole = p.len() == self.pad && p.last() == Some(&fill_byte(h.stamp().seq));
                Ok(Some(if whole { Msg::Whole(h) } else { Msg::Corrupt }))
            }
            Ok(None) => Ok(None),
            Err(x) => Err(TransportError::Setup(format!("iceoryx2 receive: {x:?}"))),
        }
    }

    fn receive_blocking(&mut self, timeout: Duration) -> Result<Option<Msg<T>>, TransportError> {
        if let Some(m) = self.try_receive()? {
            return Ok(Some(m));
        }
        match &self.l {
            Some(l) => wait_readable(l, timeout),
            None => std::thread::sleep(timeout),
        }
        self.try_receive()
    }
}

/// Blocks until the listener has a notification (or `timeout`), then consumes it (possibly
/// an old one: then this returns at once and the caller waits again). One `ppoll` with a
/// nanosecond timeout and one non-blocking receive: iceoryx2's own `timed_wait` switches the
/// socket to blocking mode, sets a receive timeout, receives and switches back (seven system
/// calls per wait, measured with `strace -c` on the plant).
fn wait_readable(l: &Listener<S>, timeout: Duration) {
    use nix::poll::{ppoll, PollFd, PollFlags};
    // SAFETY: the descriptor belongs to the listener, which outlives this call; it is only
    // borrowed here (never stored, never closed).
    let fd = unsafe { std::os::fd::BorrowedFd::borrow_raw(l.file_descriptor().native_handle()) };
    let mut fds = [PollFd::new(fd, PollFlags::POLLIN)];
    let ts = nix::sys::time::TimeSpec::from_duration(timeout);
    let _ = ppoll(&mut fds, Some(ts), None);
    let _ = l.try_wait(|_| {});
}

/// Creates this process's node with the stack's iceoryx2 configuration (its own prefix and
/// root path: never the global singleton).
pub fn node(cfg: &iceoryx2::config::Config, name: &str) -> Result<Node<S>, TransportError> {
    let nname: NodeName = name.try_into().map_err(|x| e("node name", name, x))?;
    // A node's creation cleans up dead nodes, which opens their services' segments.
    remove_abandoned_segments(cfg);
    NodeBuilder::new()
        .name(&nname)
        .config(cfg)
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<S>()
        .map_err(|x| e("node", name, x))
        .inspect(|_| restrict_node_counter(&cfg.global.prefix.to_string()))
}

/// The owner of a stack's shared memory when that is another user: the stack's segments are
/// its owner's only, so this process could not attach (iceoryx2 would fail with an error that
/// does not say why). None when they are this user's, when there are none, or for root.
pub fn foreign_owner(cfg: &iceoryx2::config::Config) -> Option<u32> {
    use std::os::unix::fs::MetadataExt;
    let prefix = cfg.global.prefix.to_string();
    let me = nix::unistd::geteuid();
    if prefix.is_empty() || me.is_root() {
        return None;
    }
    let other = shm_entries(&prefix)
        .filter_map(|f| f.metadata().ok())
        .map(|m| m.uid())
        .find(|u| *u != me.as_raw());
    other
}

/// iceoryx2 creates its per-prefix node-id counter (`<prefix>…global_mgmt` in /dev/shm)
/// readable and writable by everyone (any process may take a node id); every other segment
/// of a stack is the owner's only. The stack's processes run as one user, and another user
/// able to write the counter could make node ids collide: the owner only, for that too.
/// Best effort: a process that does not own the file leaves it as it is.
fn restrict_node_counter(prefix: &str) {
    use std::os::unix::fs::PermissionsExt;
    if prefix.is_empty() {
        return;
    }
    for f in shm_entries(prefix) {
        if f.file_name().to_string_lossy().ends_with(".global_mgmt") {
            let _ = std::fs::set_permissions(f.path(), std::fs::Permissions::from_mode(0o600));
        }
    }
}

/// Removes what dead nodes of this configuration left behind (shared memory, node and service
/// files), waiting up to `timeout` for their locks. Returns how many nodes were cleaned. Only
/// once every process of the stack has exited (see [`remove_unfinished_segments`]).
pub fn cleanup_dead_nodes(cfg: &iceoryx2::config::Config, timeout: Duration) -> usize {
    remove_unfinished_segments(&cfg.global.prefix.to_string(), Duration::ZERO);
    match node(cfg, "cleanup") {
        Ok(n) => n.blocking_cleanup_dead_nodes(timeout).cleanups as usize,
        Err(_) => 0,
    }
}

/// The shortest time a segment must stay unfinished, unchanged, before a starting process
/// takes it for abandoned (iceoryx2's own `creation_timeout`, after which it reports a
/// segment as hanging in creation, when that is longer). A creator sizes a segment and makes
/// it readable within a few system calls of creating it.
pub const ABANDONED_AFTER: Duration = Duration::from_secs(1);

/// Before this process creates iceoryx2 resources of the stack (its node, a service):
/// removes the stack's segments that a process died creating (see
/// [`remove_unfinished_segments`]).
fn remove_abandoned_segments(cfg: &iceoryx2::config::Config) -> usize {
    let settle = cfg.global.creation_timeout.max(ABANDONED_AFTER);
    remove_unfinished_segments(&cfg.global.prefix.to_string(), settle)
}

/// The entries of /dev/shm that carry this prefix (a stack's segments).
fn shm_entries(prefix: &str) -> impl Iterator<Item = std::fs::DirEntry> + '_ {
    std::fs::read_dir("/dev/shm")
        .into_iter()
        .flatten()
        .flatten()
        .filter(move |f| f.file_name().to_string_lossy().starts_with(prefix))
}

/// An unfinished segment as seen at one moment: which file it is (inode) and its last change.
#[derive(Debug, Clone, PartialEq, Eq)]
struct Unfinished {
    path: std::path::PathBuf,
    inode: u64,
    len: u64,
    mode: u32,
    changed: (i64, i64),
}

/// The segments with this prefix that are unfinished: size zero, or not yet readable by their
/// owner (iceoryx2 keeps a segment write-only until it has initialised it).
fn unfinished_segments(prefix: &str) -> Vec<Unfinished> {
    use std::os::unix::fs::{MetadataExt, PermissionsExt};
    shm_entries(prefix)
        .filter_map(|f| Some((f.path(), f.metadata().ok()?)))
        .filter(|(_, m)| m.len() == 0 || m.permissions().mode() & 0o400 == 0)
        .map(|(path, m)| Unfinished {
            path,
            inode: m.ino(),
            len: m.len(),
            mode: m.mode(),
            changed: (m.ctime(), m.ctime_nsec()),
        })
        .collect()
}

/// Removes the shared-memory segments with this prefix that are unfinished and stay so,
/// unchanged (the same file, no change of size, content or mode), over `settle`: what a
/// process killed while it created a service leaves, a segment of size zero or one its creator
/// never made readable. iceoryx2 0.10 waits for such a segment to be finished, and for one of
/// size zero it waits forever (its `posix_shared_memory` open has no timeout there): a plant
/// that died at start-up once left `trms run` waiting in its cleanup for good, and a service
/// restarted after such a death hung opening its ports (`tests/abandoned.rs`). It waits only
/// while there is an unfinished segment, and no longer than until those it saw are finished
/// (a sibling starting at the same moment costs it milliseconds; an abandoned one `settle`).
/// Judged by looks, not by the clock's time, so a step of the wall clock changes nothing; a
/// creator stopped for longer than `settle` in the middle of creating a segment would lose it.
/// `settle` zero: for after every process of the stack has exited, when no creator is left.
/// Returns how many were removed.
fn remove_unfinished_segments(prefix: &str, settle: Duration) -> usize {
    if prefix.is_empty() {
        return 0;
    }
    let mut left = unfinished_segments(prefix);
    let start = std::time::Instant::now();
    // Look again every few milliseconds: a sibling's segment being made is finished within
    // a few system calls, and then this start need not wait any longer.
    while !left.is_empty() && start.elapsed() < settle {
        std::thread::sleep(LOOK_AGAIN.min(settle));
        let now = unfinished_segments(prefix);
        left.retain(|u| now.contains(u));
    }
    left.into_iter()
        .filter(|u| std::fs::remove_file(&u.path).is_ok())
        .count()
}

/// How often an unfinished segment is looked at again while it is given time to be finished.
const LOOK_AGAIN: Duration = Duration::from_millis(10);

/// After every process of a run has exited: removes whatever still carries the run's unique
/// prefix (iceoryx2 keeps a per-prefix management segment in /dev/shm), so a run leaves
/// nothing behind. Returns how many entries were removed.
pub fn remove_leftovers(cfg: &iceoryx2::config::Config) -> usize {
    let prefix = cfg.global.prefix.to_string();
    if prefix.is_empty() {
        return 0;
    }
    let mut removed = 0;
    let root = std::path::PathBuf::from(cfg.global.root_path().to_string());
    let mut remove_prefixed = |dir: &std::path::Path| -> bool {
        let mut ours = false;
        if let Ok(rd) = std::fs::read_dir(dir) {
            for f in rd.flatten() {
                if f.file_name().to_string_lossy().starts_with(&prefix) {
                    ours = true;
                    if std::fs::remove_file(f.path()).is_ok() {
                        removed += 1;
                    }
                }
            }
        }
        ours
    };
    for dir in [
        std::path::PathBuf::from("/dev/shm"),
        root.clone(),
        root.join("services"),
        root.join("nodes"),
    ] {
        remove_prefixed(&dir);
    }
    // A node killed before it could clean up leaves a directory named by its id (not by the
    // prefix) holding prefixed files: remove those, and the directory once it is empty.
    if let Ok(rd) = std::fs::read_dir(root.join("nodes")) {
        for d in rd.flatten().filter(|d| d.path().is_dir()) {
            if remove_prefixed(&d.path()) {
                let _ = std::fs::remove_dir(d.path());
            }
        }
    }
    removed
}

#[cfg(test)]
mod tests {
    use std::os::unix::fs::PermissionsExt;
    use std::time::Duration;

    /// Segments left half-made (size zero, or never made readable) go once they have stayed
    /// so over the wait; finished ones, those of other prefixes, and one its creator finishes
    /// during the wait stay.
    #[test]
    fn unfinished_segments_are_removed_and_finished_ones_kept() {
        let prefix = format!("trmsunfinished{}_", std::process::id());
        let make = |name: &str, len: usize, mode: u32| {
            let p = std::path::Path::new("/dev/shm").join(format!("{prefix}{name}"));
            std::fs::write(&p, vec![0u8; len]).unwrap();
            std::fs::set_permissions(&p, std::fs::Permissions::from_mode(mode)).unwrap();
            p
        };
        let empty_write_only = make("a.dynamic", 0, 0o200);
        let empty_readable = make("b.dynamic", 0, 0o600);
        let sized_write_only = make("c.event_mgmt", 100, 0o200);
        let finished = make("d.dynamic", 64, 0o600);
        let being_made = make("f.dynamic", 0, 0o200);
        let other = std::path::Path::new("/dev/shm").join(format!("x{prefix}e.dynamic"));
        std::fs::write(&other, b"").unwrap();
        // Its creator sizes it and makes it readable while the remover waits.
        let creator = {
            let p = being_made.clone();
            std::thread::spawn(move || {
                std::thread::sleep(Duration::from_millis(100));
                let f = std::fs::OpenOptions::new().write(true).open(&p).unwrap();
                f.set_len(64).unwrap();
                std::fs::set_permissions(&p, std::fs::Permissions::from_mode(0o600)).unwrap();
            })
        };
        let t0 = std::time::Instant::now();
        assert_eq!(
            super::remove_unfinished_segments(&prefix, Duration::from_millis(400)),
            3
        );
        assert!(t0.elapsed() >= Duration::from_millis(400));
        creator.join().unwrap();
        for p in [&empty_write_only, &empty_readable, &sized_write_only] {
            assert!(!p.exists(), "{} left", p.display());
        }
        assert!(finished.exists() && being_made.exists() && other.exists());
        // A sibling's segment being made: waited for only until it is finished, then kept.
        let sibling = make("g.dynamic", 0, 0o200);
        let finisher = {
            let p = sibling.clone();
            std::thread::spawn(move || {
                std::thread::sleep(Duration::from_millis(50));
                std::fs::OpenOptions::new()
                    .write(true)
                    .open(&p)
                    .unwrap()
                    .set_len(64)
                    .unwrap();
                std::fs::set_permissions(&p, std::fs::Permissions::from_mode(0o600)).unwrap();
            })
        };
        let t0 = std::time::Instant::now();
        assert_eq!(
            super::remove_unfinished_segments(&prefix, Duration::from_secs(5)),
            0
        );
        assert!(
            t0.elapsed() < Duration::from_secs(5),
            "waited out the settle time"
        );
        finisher.join().unwrap();
        assert!(sibling.exists());
        let _ = std::fs::remove_file(&sibling);
        // Nothing unfinished: no wait at all.
        let t0 = std::time::Instant::now();
        assert_eq!(
            super::remove_unfinished_segments(&prefix, Duration::from_secs(5)),
            0
        );
        assert!(t0.elapsed() < Duration::from_secs(5));
        for p in [&finished, &being_made, &other] {
            let _ = std::fs::remove_file(p);
        }
        assert_eq!(super::remove_unfinished_segments("", Duration::ZERO), 0);
    }
}
