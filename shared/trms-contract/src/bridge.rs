//! The `[bridge]` section of the stack's TOML: whether `trms run` (or systemd) starts the
//! zenoh bridge, how it meets its peers, and what it publishes how often; and the bridge's
//! key space, so the bridge and the remote monitor build the same keys from one place.
//!
//! ```toml
//! [bridge]
//! enabled = true
//! mode = "peer"
//! listen = ["tcp/127.0.0.1:7447"]
//! connect = []
//! key_prefix = "trms"
//! decimation = 20
//! ```

use serde::{Deserialize, Serialize};
use thiserror::Error;

/// How the bridge's zenoh session takes part in the network (zenoh's own modes).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ZenohMode {
    /// Talks to other peers directly (listens and/or connects).
    #[default]
    Peer,
    /// Connects to a router (or a peer) only; needs `connect`.
    Client,
    /// Routes for others too.
    Router,
}

impl ZenohMode {
    pub fn name(self) -> &'static str {
        match self {
            ZenohMode::Peer => "peer",
            ZenohMode::Client => "client",
            ZenohMode::Router => "router",
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct BridgeSection {
    /// Start the bridge with the stack (`trms run`; under systemd: enable trms-bridge.service).
    pub enabled: bool,
    pub mode: ZenohMode,
    /// Endpoints the bridge listens on, e.g. `tcp/0.0.0.0:7447` (TCP is the transport built in).
    pub listen: Vec<String>,
    /// Endpoints the bridge connects to (retried for as long as it runs).
    pub connect: Vec<String>,
    /// First chunk of every key: the bridge publishes under `<key_prefix>/<instance>/...`.
    pub key_prefix: String,
    /// Publish the measurement, estimate and command of every Nth tick (20: 50 Hz at 1 kHz).
    pub decimation: u64,
    /// Snapshots (the monitor's whole view) per second.
    pub snapshot_hz: f64,
    /// Period of the latency summaries, ms.
    pub latency_period_ms: u64,
    /// How often the bridge drains its subscribers, ms (as the logger: no wake-up per tick).
    pub poll_ms: u64,
    /// zenoh's multicast scouting (peers finding each other on the LAN by themselves); off:
    /// only the configured endpoints.
    pub multicast_scouting: bool,
}

impl Default for BridgeSection {
    fn default() -> Self {
        Self {
            enabled: false,
            mode: ZenohMode::Peer,
            listen: Vec::new(),
            connect: Vec::new(),
            key_prefix: "trms".into(),
            decimation: 20,
            snapshot_hz: 20.0,
            latency_period_ms: 1000,
            poll_ms: 10,
            multicast_scouting: false,
        }
    }
}

#[derive(Debug, Error)]
#[error("bridge.{key}: {reason}")]
pub struct BridgeError {
    pub key: &'static str,
    pub reason: String,
}

fn bad(key: &'static str, reason: impl Into<String>) -> BridgeError {
    BridgeError {
        key,
        reason: reason.into(),
    }
}

/// Checks an endpoint of the transport built in: `tcp/HOST:PORT` (HOST a name, an IPv4
/// address or a bracketed IPv6 address).
pub fn check_endpoint(e: &str) -> Result<(), String> {
    let addr = e
        .strip_prefix("tcp/")
        .ok_or_else(|| format!("`{e}` must be tcp/HOST:PORT (TCP is the transport built in)"))?;
    let (host, port) = addr
        .rsplit_once(':')
        .ok_or_else(|| format!("`{e}` has no :PORT"))?;
    if host.is_empty() || host.contains(char::is_whitespace) {
        return Err(format!("`{e}` has no host"));
    }
    port.parse::<u16>()
        .map_err(|_| format!("`{e}`: port `{port}` is not 0-65535"))?;
    Ok(())
}

/// A key chunk the bridge may use: non-empty, none of zenoh's wildcard or reserved
/// characters.
fn check_chunks(p: &str) -> Result<(), String> {
    if p.is_empty() || p.split('/').any(|c| c.is_empty()) {
        return Err(format!(
            "`{p}` must be non-empty chunks separated by single `/`"
        ));
    }
    if let Some(c) = p.chars().find(|c| "*$?#".contains(*c) || c.is_whitespace()) {
        return Err(format!("`{p}` must not contain `{c}`"));
    }
    Ok(())
}

impl BridgeSection {
    /// Validates the section (`socket_transport`: the stack's samples travel over sockets,
    /// which a tool such as the bridge cannot attach to).
    pub fn validate(&self, socket_transport: bool) -> Result<(), BridgeError> {
        for e in self.listen.iter() {
            check_endpoint(e).map_err(|r| bad("listen", r))?;
        }
        for e in self.connect.iter() {
            check_endpoint(e).map_err(|r| bad("connect", r))?;
        }
        check_chunks(&self.key_prefix).map_err(|r| bad("key_prefix", r))?;
        if !(1..=100_000).contains(&self.decimation) {
            return Err(bad(
                "decimation",
                format!("{} must be 1-100000 ticks", self.decimation),
            ));
        }
        if !(self.snapshot_hz.is_finite() && self.snapshot_hz > 0.0 && self.snapshot_hz <= 1000.0) {
            return Err(bad(
                "snapshot_hz",
                format!("{} must be in (0, 1000]", self.snapshot_hz),
            ));
        }
        if !(10..=60_000).contains(&self.latency_period_ms) {
            return Err(bad(
                "latency_period_ms",
                format!("{} must be 10-60000 ms", self.latency_period_ms),
            ));
        }
        if !(1..=1000).contains(&self.poll_ms) {
            return Err(bad(
                "poll_ms",
                format!("{} must be 1-1000 ms", self.poll_ms),
            ));
        }
        if self.mode == ZenohMode::Client && self.connect.is_empty() {
            return Err(bad("connect", "a client needs an endpoint to connect to"));
        }
        if self.enabled {
            if socket_transport {
                return Err(bad(
                    "enabled",
                    "the bridge attaches over iceoryx2 only (stack.transport is a socket)",
                ));
            }
            if self.listen.is_empty() && self.connect.is_empty() && !self.multicast_scouting {
                return Err(bad(
                    "listen",
                    "an enabled bridge needs a listen or connect endpoint (or multicast_scouting)",
                ));
            }
        }
        Ok(())
    }
}

/// The bridge's key space: `<prefix>/<instance>/<what>`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Keys {
    pub prefix: String,
    pub instance: String,
}

/// What the bridge publishes, one key each (health per service: `health/<service>`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Key {
    /// The whole view ([`crate::monitor::Snapshot`], JSON), `snapshot_hz` times a second.
    Snapshot,
    /// Each service's health report ([`crate::monitor::HealthReport`], JSON), as it comes.
    Health,
    /// A safe-state episode when it begins and when it ends ([`crate::monitor::EpisodeView`]).
    Episode,
    /// Latency over the rolling window and since start ([`crate::monitor::LatencyView`]).
    Latency,
    /// Every `decimation`th sample, as its `#[repr(C)]` bytes (encoding names the type).
    Measurement,
    Estimate,
    Command,
}

impl Key {
    pub const ALL: [Key; 7] = [
        Key::Snapshot,
        Key::Health,
        Key::Episode,
        Key::Latency,
        Key::Measurement,
        Key::Estimate,
        Key::Command,
    ];
    pub fn name(self) -> &'static str {
        match self {
            Key::Snapshot => "snapshot",
            Key::Health => "health",
            Key::Episode => "episode",
            Key::Latency => "latency",
            Key::Measurement => "measurement",
            Key::Estimate => "estimate",
            Key::Command => "command",
        }
    }
    pub fn from_name(s: &str) -> Option<Key> {
        Self::ALL.into_iter().find(|k| k.name() == s)
    }
}

impl Keys {
    pub fn new(prefix: &str, instance: &str) -> Self {
        Self {
            prefix: prefix.to_string(),
            instance: instance.to_string(),
        }
    }
    /// `<prefix>/<instance>/<key>`.
    pub fn key(&self, k: Key) -> String {
        format!("{}/{}/{}", self.prefix, self.instance, k.name())
    }
    /// Everything one instance publishes.
    pub fn all(&self) -> String {
        format!("{}/{}/**", self.prefix, self.instance)
    }
    /// What a key of this space is: (instance, key); None for a key outside it.
    pub fn parse<'a>(prefix: &str, key: &'a str) -> Option<(&'a str, Key)> {
        let rest = key.strip_prefix(prefix)?.strip_prefix('/')?;
        let (instance, what) = rest.split_once('/')?;
        let what = what.split('/').next()?;
        Some((instance, Key::from_name(what)?))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn endpoints_are_checked() {
        assert!(check_endpoint("tcp/127.0.0.1:7447").is_ok());
        assert!(check_endpoint("tcp/[::1]:7447").is_ok());
        assert!(check_endpoint("tcp/lab-pc.local:0").is_ok());
        for e in [
            "udp/127.0.0.1:7447",
            "tcp/127.0.0.1",
            "tcp/:7447",
            "tcp/h:99999",
        ] {
            assert!(check_endpoint(e).is_err(), "{e}");
        }
    }

    #[test]
    fn bad_values_name_their_key() {
        let ok = BridgeSection {
            enabled: true,
            listen: vec!["tcp/127.0.0.1:7447".into()],
            ..Default::default()
        };
        assert!(ok.validate(false).is_ok());
        let e = ok.validate(true).unwrap_err();
        assert_eq!(e.key, "enabled");
        for (b, key) in [
            (
                BridgeSection {
                    listen: vec![],
                    ..ok.clone()
                },
                "listen",
            ),
            (
                BridgeSection {
                    key_prefix: "trms/*".into(),
                    ..ok.clone()
                },
                "key_prefix",
            ),
            (
                BridgeSection {
                    decimation: 0,
                    ..ok.clone()
                },
                "decimation",
            ),
            (
                BridgeSection {
                    snapshot_hz: f64::NAN,
                    ..ok.clone()
                },
                "snapshot_hz",
            ),
            (
                BridgeSection {
                    mode: ZenohMode::Client,
                    ..ok.clone()
                },
                "connect",
            ),
            (
                BridgeSection {
                    connect: vec!["127.0.0.1:7447".into()],
                    ..ok.clone()
                },
                "connect",
            ),
        ] {
            let e = b.validate(false).unwrap_err();
            assert_eq!(e.key, key, "{e}");
            assert!(e.to_string().starts_with(&format!("bridge.{key}: ")), "{e}");
        }
    }

    #[test]
    fn keys_round_trip() {
        let k = Keys::new("lab/trms", "rig1");
        assert_eq!(k.key(Key::Snapshot), "lab/trms/rig1/snapshot");
        assert_eq!(k.all(), "lab/trms/rig1/**");
        for key in Key::ALL {
            assert_eq!(
                Keys::parse("lab/trms", &k.key(key)),
                Some(("rig1", key)),
                "{key:?}"
            );
        }
        assert_eq!(
            Keys::parse("lab/trms", "lab/trms/rig1/health/plant"),
            Some(("rig1", Key::Health))
        );
        assert_eq!(Keys::parse("lab/trms", "other/rig1/snapshot"), None);
        assert_eq!(Keys::parse("lab/trms", "lab/trms/rig1/nope"), None);
    }
}
