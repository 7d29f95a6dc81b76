//! Where the monitor's view comes from: the stack itself (attached here) or its bridge.

use anyhow::Context;
use std::time::Duration;
use trms_contract::monitor::Snapshot;
use trms_runtime::clock::now_ns;
use trms_watch::attach::{locate, Local, Where};
use trms_watch::chart::Chart;
use trms_watch::remote::Remote;
use trms_watch::watch::{Watch, WatchConfig};

pub enum Feed {
    Local {
        /// Dropped at the end of the run: the stack's cleanup then finds nothing of ours.
        local: Option<Box<Local>>,
        watch: Box<Watch>,
        label: String,
    },
    Remote {
        remote: Box<Remote>,
        endpoint: String,
    },
}

impl Feed {
    pub fn local(w: &Where) -> anyhow::Result<Self> {
        let found = locate(w)?;
        let local = Local::attach(&found, "monitor")?;
        let label = match w {
            Where::Run(d) => d.display().to_string(),
            Where::Config(f) => f.display().to_string(),
        };
        Ok(Feed::Local {
            local: Some(Box::new(local)),
            watch: Box::new(Watch::new(WatchConfig::from_stack(&found.cfg, true))),
            label,
        })
    }

    pub fn remote(endpoint: &str, prefix: &str, instance: Option<&str>) -> anyhow::Result<Self> {
        let remote = Remote::connect(endpoint, prefix, instance, 10.0)
            .with_context(|| format!("cannot open a zenoh session to {endpoint}"))?;
        Ok(Feed::Remote {
            remote: Box::new(remote),
            endpoint: endpoint.to_string(),
        })
    }

    pub fn is_remote(&self) -> bool {
        matches!(self, Feed::Remote { .. })
    }

    /// Where it looks (for the title line).
    pub fn source(&self) -> String {
        match self {
            Feed::Local { label, .. } => format!("local {label}"),
            Feed::Remote {
                remote, endpoint, ..
            } => match remote.instance() {
                Some(i) => format!("zenoh {endpoint} ({i})"),
                None => format!("zenoh {endpoint}"),
            },
        }
    }

    /// Takes what arrived, waiting up to `wait` (locally: sleeping it first, as the logger
    /// polls); whether a new snapshot is there (remote) or anything came (local).
    pub fn poll(&mut self, wait: Duration) -> anyhow::Result<bool> {
        match self {
            Feed::Local { local, watch, .. } => {
                std::thread::sleep(wait);
                let Some(l) = local else { return Ok(false) };
                let p = l.poll(watch, |_| {}, |_| {})?;
                if watch.ended() {
                    *local = None;
                }
                Ok(p.samples > 0)
            }
            Feed::Remote { remote, .. } => Ok(remote.poll_wait(wait) > 0),
        }
    }

    pub fn has_data(&self) -> bool {
        match self {
            Feed::Local { watch, .. } => watch.last_measurement().is_some(),
            Feed::Remote { remote, .. } => remote.latest().is_some(),
        }
    }

    pub fn ended(&self) -> bool {
        match self {
            Feed::Local { watch, .. } => watch.ended(),
            Feed::Remote { remote, .. } => remote.latest().is_some_and(|s| s.ended),
        }
    }

    pub fn no_data_reason(&self, waited: Duration) -> String {
        match self {
            Feed::Local { watch, .. } => format!(
                "the stack `{}` is not ticking: no measurement within {waited:?}",
                watch.config().instance
            ),
            Feed::Remote { endpoint, .. } => format!(
                "no snapshot from {endpoint} within {waited:?} (is a bridge there, with [bridge] enabled?)"
            ),
        }
    }

    /// The view now (None before any data).
    pub fn snapshot(&mut self) -> Option<Snapshot> {
        match self {
            Feed::Local { watch, .. } => watch
                .last_measurement()
                .is_some()
                .then(|| watch.snapshot(now_ns())),
            Feed::Remote { remote, .. } => remote.latest().cloned(),
        }
    }

    pub fn chart(&self) -> &Chart {
        match self {
            Feed::Local { watch, .. } => watch.chart(),
            Feed::Remote { remote, .. } => remote.chart(),
        }
    }

    /// Remote: (age of the latest snapshot, p50, p99 of the recent ones), ms.
    pub fn remote_age_ms(&self) -> Option<(f64, f64, f64)> {
        match self {
            Feed::Local { .. } => None,
            Feed::Remote { remote, .. } => {
                let (p50, p99, _) = remote.age_percentiles()?;
                let ms = |ns: u64| ns as f64 / 1e6;
                Some((ms(remote.latest_age_ns), ms(p50), ms(p99)))
            }
        }
    }

    /// The snapshot as JSON, with `remote: {endpoint, age_ms}` when it came over zenoh.
    pub fn with_remote_fields(&self, s: &Snapshot) -> serde_json::Value {
        let mut v = serde_json::to_value(s).unwrap_or_default();
        if let (Feed::Remote { endpoint, remote }, Some(o)) = (self, v.as_object_mut()) {
            o.insert(
                "remote".into(),
                serde_json::json!({
                    "endpoint": endpoint,
                    "age_ms": remote.latest_age_ns as f64 / 1e6,
                }),
            );
        }
        v
    }
}
