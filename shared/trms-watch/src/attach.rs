//! Finding a running stack and attaching to it read-only, like the logger: its own polled
//! subscribers (no listener, so no publisher ever wakes it), its own buffers (when it lags,
//! the publishers overwrite its oldest samples: safe overflow, no back-pressure), and as a
//! tool, so the plant's start-up wiring never counts it. Killing it changes nothing in the
//! loop.

use crate::watch::Watch;
use std::path::{Path, PathBuf};
use thiserror::Error;
use trms_contract::run::{Pids, Restarts, PIDS_FILE, RESTARTS_FILE, STACK_FILE};
use trms_contract::samples::{CommandV2, EstimateV2, HealthV1, MeasurementV2, Sample};
use trms_contract::stack::StackConfig;
use trms_contract::summary::read_json;
use trms_contract::topic::ServiceId;
use trms_runtime::clock::now_ns;
use trms_runtime::transport::{
    foreign_owner, Endpoint, Msg, Ports, Subscribe, TransportError, Wake,
};

/// Where to look for a stack.
#[derive(Debug, Clone)]
pub enum Where {
    /// A run directory of `trms run` (its `stack.toml` and `pids.json`).
    Run(PathBuf),
    /// The stack configuration the services were started with (systemd: /etc/trms/stack.toml).
    Config(PathBuf),
}

#[derive(Debug, Error)]
pub enum AttachError {
    /// Nothing runs there (the one line a user sees).
    #[error("{0}")]
    NoStack(String),
    #[error(transparent)]
    Transport(#[from] TransportError),
}

/// A stack found running.
#[derive(Debug, Clone)]
pub struct Found {
    pub cfg: StackConfig,
    pub run_dir: Option<PathBuf>,
}

fn no(msg: String) -> AttachError {
    AttachError::NoStack(msg)
}

/// Whether the stack's measurement service exists, without creating it (a monitor of a
/// stack that is not there must leave nothing behind in shared memory).
fn measurement_service_exists(cfg: &StackConfig) -> bool {
    use iceoryx2::prelude::*;
    let Ok(ice) = cfg.iceoryx() else { return false };
    let name = format!("{}/{}", cfg.stack.instance, MeasurementV2::TOPIC.name());
    let Ok(sname) = ServiceName::new(&name) else {
        return false;
    };
    matches!(
        ipc::Service::does_exist(&sname, &ice, MessagingPattern::PublishSubscribe),
        Ok(true)
    )
}

/// Finds the stack `w` names, running.
pub fn locate(w: &Where) -> Result<Found, AttachError> {
    let (cfg, run_dir) = match w {
        Where::Run(dir) => {
            let toml = dir.join(STACK_FILE);
            if !toml.exists() {
                return Err(no(format!(
                    "no stack in {}: it has no {STACK_FILE}",
                    dir.display()
                )));
            }
            let cfg = StackConfig::load(&toml).map_err(|e| no(e.to_string()))?;
            let pids: Pids = read_json(&dir.join(PIDS_FILE)).map_err(|_| {
                no(format!(
                    "no stack running in {}: no {PIDS_FILE}",
                    dir.display()
                ))
            })?;
            let alive = pids
                .get(&ServiceId::Plant)
                .is_some_and(|p| crate::board::pid_exists(*p));
            if !alive {
                return Err(no(format!(
                    "no stack running in {}: its plant has exited",
                    dir.display()
                )));
            }
            (cfg, Some(dir.clone()))
        }
        Where::Config(file) => {
            if !file.exists() {
                return Err(no(format!("no stack configured at {}", file.display())));
            }
            let cfg = StackConfig::load(file).map_err(|e| no(e.to_string()))?;
            (cfg, None)
        }
    };
    if cfg.stack.transport.is_socket() {
        return Err(no(format!(
            "the stack's samples travel over {} sockets: a monitor attaches over iceoryx2 only",
            cfg.stack.transport.name()
        )));
    }
    if let Some(uid) = cfg.iceoryx().ok().as_ref().and_then(foreign_owner) {
        return Err(no(format!(
            "not permitted: the stack of instance `{}` belongs to uid {uid}, and only that user (or root) may attach to it",
            cfg.stack.instance
        )));
    }
    if !measurement_service_exists(&cfg) {
        return Err(no(format!(
            "no stack running as instance `{}` (prefix `{}`): no measurement service",
            cfg.stack.instance, cfg.stack.iceoryx_prefix
        )));
    }
    Ok(Found { cfg, run_dir })
}

/// A loop subscriber's own queue (a second of samples at 1 kHz).
pub const BUFFER: usize = 1024;

/// The attached subscribers.
pub struct Local {
    ports: Ports,
    measurement: Box<dyn Subscribe<MeasurementV2>>,
    estimate: Box<dyn Subscribe<EstimateV2>>,
    command: Box<dyn Subscribe<CommandV2>>,
    health: Box<dyn Subscribe<HealthV1>>,
    run_dir: Option<PathBuf>,
    files_read_ns: u64,
    /// Messages whose bytes were damaged.
    pub corrupt: u64,
}

/// What one poll brought.
#[derive(Debug, Default, Clone, Copy)]
pub struct Polled {
    pub measurements: u64,
    pub samples: u64,
}

/// Drains one subscriber into `f`; (whole samples, corrupt ones).
fn drain<T: Sample>(
    rx: &mut dyn Subscribe<T>,
    mut f: impl FnMut(&T),
) -> Result<(u64, u64), TransportError> {
    let (mut n, mut bad) = (0, 0);
    while let Some(m) = rx.try_receive()? {
        match m {
            Msg::Whole(s) => {
                n += 1;
                f(&s);
            }
            Msg::Corrupt => bad += 1,
        }
    }
    Ok((n, bad))
}

impl Local {
    /// Attaches as the tool `name` ("monitor", "bridge").
    pub fn attach(found: &Found, name: &'static str) -> Result<Self, AttachError> {
        let ports = Ports::open(&found.cfg, Endpoint::Tool(name))?;
        Ok(Self {
            health: ports.subscriber(Wake::Polled, 64)?,
            command: ports.subscriber(Wake::Polled, BUFFER)?,
            estimate: ports.subscriber(Wake::Polled, BUFFER)?,
            measurement: ports.subscriber(Wake::Polled, BUFFER)?,
            ports,
            run_dir: found.run_dir.clone(),
            files_read_ns: 0,
            corrupt: 0,
        })
    }

    /// The ports (for a health publisher of the attached service).
    pub fn ports(&self) -> &Ports {
        &self.ports
    }

    /// Drains every topic into `w`, with `on_*` seeing each sample too (the bridge forwards
    /// them); then judges the safe state (`on_episode`), and once a second reads the run's
    /// files (restarts).
    pub fn poll(
        &mut self,
        w: &mut Watch,
        mut on_sample: impl FnMut(SampleRef<'_>),
        on_episode: impl FnMut(crate::safe::Change),
    ) -> Result<Polled, TransportError> {
        let now = now_ns();
        let mut p = Polled::default();
        let (n, b1) = drain(&mut *self.measurement, |m| {
            w.measurement(m, now);
            on_sample(SampleRef::Measurement(m));
        })?;
        p.measurements = n;
        let (h, b2) = drain(&mut *self.health, |h| {
            if let Some(r) = w.health(h) {
                on_sample(SampleRef::Health(&r));
            }
        })?;
        let (e, b3) = drain(&mut *self.estimate, |e| {
            w.estimate(e, now);
            on_sample(SampleRef::Estimate(e));
        })?;
        let (c, b4) = drain(&mut *self.command, |c| {
            w.command(c, now);
            on_sample(SampleRef::Command(c));
        })?;
        p.samples = n + h + e + c;
        self.corrupt += b1 + b2 + b3 + b4;
        w.after_poll(on_episode);
        if now.saturating_sub(self.files_read_ns) > 1_000_000_000 {
            self.files_read_ns = now;
            if let Some(d) = &self.run_dir {
                let (pids, restarts) = run_files(d);
                w.board.run_files(pids.as_ref(), restarts.as_ref());
            }
        }
        Ok(p)
    }
}

/// A sample as a poll hands it on.
#[derive(Debug, Clone, Copy)]
pub enum SampleRef<'a> {
    Measurement(&'a MeasurementV2),
    Estimate(&'a EstimateV2),
    Command(&'a CommandV2),
    Health(&'a trms_contract::monitor::HealthReport),
}

/// The run's `pids.json` and `restarts.json` (either may be missing or being rewritten).
pub fn run_files(dir: &Path) -> (Option<Pids>, Option<Restarts>) {
    (
        read_json(&dir.join(PIDS_FILE)).ok(),
        read_json(&dir.join(RESTARTS_FILE)).ok(),
    )
}
