//! The bridge's zenoh side as a small state machine: down (retrying to open the session
//! every [`RETRY`]) or up (its publishers declared). A put never blocks (congestion: drop),
//! so a dead network or a dead peer costs the bridge nothing but the messages; zenoh itself
//! reconnects to the `connect` endpoints in the background.

use std::time::Duration;
use trms_contract::bridge::{Key, Keys};
use trms_watch::link::SessionSpec;
use zenoh::bytes::Encoding;
use zenoh::pubsub::Publisher;
use zenoh::qos::CongestionControl;
use zenoh::Wait;

pub const RETRY: Duration = Duration::from_secs(1);

struct Up {
    session: zenoh::Session,
    publishers: Vec<(Key, Publisher<'static>)>,
}

pub struct Link {
    spec: SessionSpec,
    keys: Keys,
    up: Option<Up>,
    next_try_ns: u64,
    pub sessions: u64,
    pub published: u64,
    pub failed: u64,
    /// The last reason the session could not be opened (printed once per change).
    last_error: String,
}

impl Link {
    pub fn new(spec: SessionSpec, keys: Keys) -> Self {
        Self {
            spec,
            keys,
            up: None,
            next_try_ns: 0,
            sessions: 0,
            published: 0,
            failed: 0,
            last_error: String::new(),
        }
    }

    /// Opens the session if it is down and a retry is due.
    pub fn ensure(&mut self, now_ns: u64) {
        if self.up.is_some() || now_ns < self.next_try_ns {
            return;
        }
        self.next_try_ns = now_ns + RETRY.as_nanos() as u64;
        match self.open() {
            Ok(up) => {
                self.sessions += 1;
                self.last_error.clear();
                eprintln!(
                    "bridge: zenoh session up (listen {:?}, connect {:?}), publishing under {}",
                    self.spec.listen,
                    self.spec.connect,
                    self.keys.all()
                );
                self.up = Some(up);
            }
            Err(e) => {
                if e != self.last_error {
                    eprintln!("bridge: {e}; retrying every {RETRY:?}");
                    self.last_error = e;
                }
            }
        }
    }

    fn open(&self) -> Result<Up, String> {
        let session = self.spec.open().map_err(|e| e.to_string())?;
        let mut publishers = Vec::new();
        for k in [
            Key::Snapshot,
            Key::Latency,
            Key::Episode,
            Key::Measurement,
            Key::Estimate,
            Key::Command,
        ] {
            let p = session
                .declare_publisher(self.keys.key(k))
                .congestion_control(CongestionControl::Drop)
                .wait()
                .map_err(|e| format!("zenoh publisher {}: {e}", self.keys.key(k)))?;
            publishers.push((k, p));
        }
        Ok(Up {
            session,
            publishers,
        })
    }

    /// Publishes `bytes` under `key` (`health`: under `health/<sub>`).
    pub fn put(&mut self, key: Key, sub: Option<&str>, encoding: Encoding, bytes: Vec<u8>) {
        let Some(up) = &self.up else {
            self.failed += 1;
            return;
        };
        let r = match (key, sub) {
            (Key::Health, Some(s)) => up
                .session
                .put(format!("{}/{s}", self.keys.key(Key::Health)), bytes)
                .encoding(encoding)
                .congestion_control(CongestionControl::Drop)
                .wait(),
            _ => match up.publishers.iter().find(|(k, _)| *k == key) {
                Some((_, p)) => p.put(bytes).encoding(encoding).wait(),
                None => return,
            },
        };
        match r {
            Ok(()) => self.published += 1,
            Err(e) => {
                self.failed += 1;
                // A closed session: open a new one at the next retry.
                if up.session.is_closed() {
                    eprintln!("bridge: zenoh session closed ({e}); reopening");
                    self.up = None;
                }
            }
        }
    }
}
