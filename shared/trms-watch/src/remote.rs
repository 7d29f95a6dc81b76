//! A stack seen through its bridge: the snapshots as the bridge built them, the charts from
//! its decimated samples, and how old each snapshot's tick is when it arrives here.

use crate::chart::{Chart, Joiner};
use crate::link::{decode_sample, LinkError, SessionSpec};
use crate::watch::unix_ns;
use std::collections::VecDeque;
use trms_contract::bridge::{Key, Keys};
use trms_contract::monitor::{Snapshot, SNAPSHOT_VERSION};
use trms_contract::samples::{CommandV2, MeasurementV2};
use zenoh::handlers::{RingChannel, RingChannelHandler};
use zenoh::pubsub::Subscriber;
use zenoh::Wait;

/// Arrival ages kept for the percentiles.
const AGES: usize = 1000;

pub struct Remote {
    _session: zenoh::Session,
    sub: Subscriber<RingChannelHandler<zenoh::sample::Sample>>,
    prefix: String,
    instance: Option<String>,
    latest: Option<Snapshot>,
    /// The age of the latest snapshot's tick when it arrived, ns.
    pub latest_age_ns: u64,
    ages: VecDeque<u64>,
    chart: Chart,
    joiner: Option<Joiner>,
    /// Messages that were not what their key says (another version, damaged).
    pub refused: u64,
    pub snapshots: u64,
}

impl Remote {
    /// Connects to a bridge at `endpoint` (retried in the background until it answers) and
    /// follows `instance` (None: the first instance that sends a snapshot).
    pub fn connect(
        endpoint: &str,
        prefix: &str,
        instance: Option<&str>,
        chart_span_s: f64,
    ) -> Result<Self, LinkError> {
        let session = SessionSpec::monitor(endpoint).open()?;
        let key = match instance {
            Some(i) => Keys::new(prefix, i).all(),
            None => format!("{prefix}/*/**"),
        };
        let sub = session
            .declare_subscriber(&key)
            .with(RingChannel::new(4096))
            .wait()
            .map_err(|e| LinkError::Open(crate::one_line(&e.to_string())))?;
        Ok(Self {
            _session: session,
            sub,
            prefix: prefix.to_string(),
            instance: instance.map(str::to_string),
            latest: None,
            latest_age_ns: 0,
            ages: VecDeque::with_capacity(AGES),
            chart: Chart::new(chart_span_s),
            joiner: None,
            refused: 0,
            snapshots: 0,
        })
    }

    pub fn latest(&self) -> Option<&Snapshot> {
        self.latest.as_ref()
    }
    pub fn chart(&self) -> &Chart {
        &self.chart
    }
    pub fn instance(&self) -> Option<&str> {
        self.instance.as_deref()
    }

    /// (p50, p99, max) of the snapshots' ages on arrival, ns, over the last ones.
    pub fn age_percentiles(&self) -> Option<(u64, u64, u64)> {
        if self.ages.is_empty() {
            return None;
        }
        let mut v: Vec<u64> = self.ages.iter().copied().collect();
        v.sort_unstable();
        let q = |p: f64| v[((v.len() - 1) as f64 * p).round() as usize];
        Some((q(0.5), q(0.99), v[v.len() - 1]))
    }

    /// Takes whatever has arrived; the number of new snapshots.
    pub fn poll(&mut self) -> usize {
        let mut n = 0;
        while let Ok(Some(s)) = self.sub.try_recv() {
            n += usize::from(self.take(&s));
        }
        n
    }

    /// Waits up to `timeout` for the next message and takes everything that came; the
    /// number of new snapshots.
    pub fn poll_wait(&mut self, timeout: std::time::Duration) -> usize {
        let mut n = 0;
        if let Ok(Some(s)) = self.sub.recv_timeout(timeout) {
            n += usize::from(self.take(&s));
        }
        n + self.poll()
    }

    /// One message; whether it was a snapshot.
    fn take(&mut self, s: &zenoh::sample::Sample) -> bool {
        let arrived = unix_ns();
        let key = s.key_expr().as_str();
        let Some((instance, what)) = Keys::parse(&self.prefix, key) else {
            return false;
        };
        if self.instance.as_deref().is_some_and(|i| i != instance) {
            return false;
        }
        let bytes = s.payload().to_bytes();
        match what {
            Key::Snapshot => {
                let snap: Snapshot = match serde_json::from_slice(&bytes) {
                    Ok(x) => x,
                    Err(_) => {
                        self.refused += 1;
                        return false;
                    }
                };
                if snap.version != SNAPSHOT_VERSION {
                    self.refused += 1;
                    return false;
                }
                self.instance.get_or_insert_with(|| instance.to_string());
                self.latest_age_ns = snap.stamps.age_ns(arrived);
                if self.ages.len() == AGES {
                    self.ages.pop_front();
                }
                self.ages.push_back(self.latest_age_ns);
                if self.joiner.is_none() {
                    self.joiner = Some(Joiner::new(1, snap.dt_s));
                }
                self.latest = Some(snap);
                self.snapshots += 1;
                true
            }
            Key::Measurement | Key::Command => {
                let Some(j) = self.joiner.as_mut() else {
                    return false;
                };
                let enc = s.encoding();
                let p = if what == Key::Measurement {
                    decode_sample::<MeasurementV2>(enc, &bytes).map(|m| j.measurement(&m))
                } else {
                    decode_sample::<CommandV2>(enc, &bytes).map(|c| j.command(&c))
                };
                match p {
                    Some(Some(p)) => self.chart.push(p),
                    Some(None) => {}
                    None => self.refused += 1,
                }
                false
            }
            _ => false,
        }
    }
}
