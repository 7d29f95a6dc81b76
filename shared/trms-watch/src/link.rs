//! zenoh for the bridge and the remote monitor: the session's configuration from
//! `[bridge]` (or a monitor's one endpoint), and what goes on the wire: JSON for the typed
//! views, the samples' own `#[repr(C)]` bytes (their versioned type name as the encoding's
//! schema) for the decimated samples.

use thiserror::Error;
use trms_contract::bridge::{BridgeSection, ZenohMode};
use trms_contract::samples::Sample;
use zenoh::bytes::Encoding;

#[derive(Debug, Error)]
pub enum LinkError {
    #[error("zenoh configuration {key}: {reason}")]
    Config { key: String, reason: String },
    #[error("zenoh session: {0}")]
    Open(String),
}

/// How a session meets others.
#[derive(Debug, Clone, PartialEq)]
pub struct SessionSpec {
    pub mode: ZenohMode,
    pub listen: Vec<String>,
    pub connect: Vec<String>,
    pub multicast_scouting: bool,
}

impl SessionSpec {
    pub fn of_bridge(b: &BridgeSection) -> Self {
        Self {
            mode: b.mode,
            listen: b.listen.clone(),
            connect: b.connect.clone(),
            multicast_scouting: b.multicast_scouting,
        }
    }

    /// A remote monitor: a peer that only connects to `endpoint` (retried until it answers;
    /// it listens nowhere).
    pub fn monitor(endpoint: &str) -> Self {
        Self {
            mode: ZenohMode::Peer,
            listen: Vec::new(),
            connect: vec![endpoint.to_string()],
            multicast_scouting: false,
        }
    }

    pub fn config(&self) -> Result<zenoh::Config, LinkError> {
        let mut c = zenoh::Config::default();
        let json = |v: &[String]| serde_json::to_string(v).unwrap_or_else(|_| "[]".into());
        let mut set = |key: &str, value: String| {
            c.insert_json5(key, &value).map_err(|e| LinkError::Config {
                key: key.to_string(),
                reason: e.to_string(),
            })
        };
        set("mode", format!("\"{}\"", self.mode.name()))?;
        set("listen/endpoints", json(&self.listen))?;
        set("connect/endpoints", json(&self.connect))?;
        // A peer that is not there yet (or went away) is retried in the background, quickly
        // at first: the bridge and a monitor start in any order and survive each other.
        set("connect/timeout_ms", "-1".into())?;
        set("connect/exit_on_failure", "false".into())?;
        set(
            "connect/retry",
            "{period_init_ms: 250, period_max_ms: 2000, period_increase_factor: 2}".into(),
        )?;
        set(
            "scouting/multicast/enabled",
            self.multicast_scouting.to_string(),
        )?;
        // No multicast: only the endpoints above (gossip would tell peers of each other).
        set(
            "scouting/gossip/enabled",
            self.multicast_scouting.to_string(),
        )?;
        Ok(c)
    }

    /// Opens the session (never blocks on a peer that is not there).
    pub fn open(&self) -> Result<zenoh::Session, LinkError> {
        use zenoh::Wait;
        zenoh::open(self.config()?)
            .wait()
            .map_err(|e| LinkError::Open(crate::one_line(&e.to_string())))
    }
}

/// The encoding of a sample type on the wire: its bytes, its versioned type name as schema.
pub fn sample_encoding<T: Sample>() -> Encoding {
    Encoding::APPLICATION_OCTET_STREAM.with_schema(std::any::type_name::<T>())
}

pub fn encode_sample<T: Sample>(s: &T) -> Vec<u8> {
    bytemuck::bytes_of(s).to_vec()
}

/// A sample from its bytes, if they are one of this version (encoding and length match).
pub fn decode_sample<T: Sample>(encoding: &Encoding, bytes: &[u8]) -> Option<T> {
    if encoding.to_string() != sample_encoding::<T>().to_string() {
        return None;
    }
    bytemuck::try_pod_read_unaligned(bytes).ok()
}

#[cfg(test)]
mod tests {
    use super::*;
    use trms_contract::samples::{CommandV2, MeasurementV2};

    #[test]
    fn samples_round_trip_and_another_type_is_refused() {
        let mut m = MeasurementV2::default();
        m.stamp.seq = 7;
        m.angle = [0.5, f64::NAN];
        let b = encode_sample(&m);
        let back: MeasurementV2 = decode_sample(&sample_encoding::<MeasurementV2>(), &b).unwrap();
        assert_eq!(back.stamp.seq, 7);
        assert!(back.angle[1].is_nan());
        assert!(decode_sample::<CommandV2>(&sample_encoding::<MeasurementV2>(), &b).is_none());
        assert!(
            decode_sample::<MeasurementV2>(&sample_encoding::<MeasurementV2>(), &b[1..]).is_none()
        );
    }

    #[test]
    fn the_configuration_takes_the_endpoints() {
        let c = SessionSpec::monitor("tcp/127.0.0.1:7447").config().unwrap();
        let s = format!("{c}");
        assert!(s.contains("tcp/127.0.0.1:7447"), "{s}");
    }
}
