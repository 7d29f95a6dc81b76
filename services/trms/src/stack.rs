//! A running stack as `trms run` (and the soak) own it: the four service processes (and the
//! zenoh bridge when `[bridge] enabled`) started in order, supervised by the restart policy of `[stack.supervision]` until the plant ends the
//! run, then stopped; and on every path out (an error, a panic, a failing test) killed and
//! their shared memory removed.

use anyhow::{bail, Context};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::time::{Duration, Instant};
use trms_contract::run::{Pids, RestartEvent, PIDS_FILE, RESTARTS_FILE};
use trms_contract::stack::{Mode, StackConfig};
use trms_contract::topic::ServiceId;
use trms_runtime::supervision::{Supervisor, Verdict};

/// How often the supervisor looks for a dead service.
const POLL: Duration = Duration::from_millis(2);

/// The service binaries are installed next to `trms`.
pub fn service_bin(s: ServiceId) -> anyhow::Result<PathBuf> {
    let exe = std::env::current_exe().context("own executable path")?;
    let p = exe
        .parent()
        .context("executable directory")?
        .join(s.binary());
    if !p.exists() {
        bail!(
            "{} not found next to trms: build the workspace (cargo build --release --workspace --bins)",
            p.display()
        );
    }
    Ok(p)
}

/// One service of the stack: how to start it, and the process when it runs.
struct Service {
    id: ServiceId,
    args: Vec<String>,
    child: Option<Child>,
    /// Ended cleanly (a stage that saw the end-of-run marker).
    finished: bool,
}

/// How a run is watched while it goes: the progress display of `trms run`, the soak's
/// fault injector.
pub trait Watch {
    /// Every 10 ms while the stack runs.
    fn tick(&mut self);
    /// After the supervisor restarted a service.
    fn restarted(&mut self, ev: &RestartEvent);
}

/// What supervision saw.
pub struct Supervised {
    pub restarts: BTreeMap<ServiceId, u32>,
    pub events: Vec<RestartEvent>,
}

pub struct Stack {
    cfg: StackConfig,
    dir: PathBuf,
    services: Vec<Service>,
    started: Instant,
}

impl Drop for Stack {
    fn drop(&mut self) {
        for s in &mut self.services {
            if let Some(c) = &mut s.child {
                let _ = c.kill();
                let _ = c.wait();
            }
        }
        trms_runtime::transport::cleanup(&self.cfg);
    }
}

impl Stack {
    /// Starts the services (the logger if configured, the controller, the observer, then the
    /// plant, which waits for the loop to be wired and starts the clock) with `config` (the
    /// run's stack.toml) and writes `pids.json` into `dir`.
    pub fn launch(
        cfg: &StackConfig,
        config: &Path,
        dir: &Path,
        args: &BTreeMap<ServiceId, Vec<String>>,
    ) -> anyhow::Result<Self> {
        let mut order = vec![ServiceId::Controller, ServiceId::Observer, ServiceId::Plant];
        if cfg.stack.logger {
            order.insert(0, ServiceId::Logger);
        }
        // The bridge is a tool to the loop (the plant never waits for it): any place will do.
        if cfg.bridge.enabled {
            order.insert(0, ServiceId::Bridge);
        }
        let mut st = Stack {
            cfg: cfg.clone(),
            dir: dir.to_path_buf(),
            services: Vec::new(),
            started: Instant::now(),
        };
        for id in order {
            let mut a = vec![
                "--config".to_string(),
                config.to_string_lossy().into_owned(),
            ];
            a.extend(args.get(&id).cloned().unwrap_or_default());
            st.services.push(Service {
                id,
                args: a,
                child: None,
                finished: false,
            });
            let i = st.services.len() - 1;
            st.start(i)?;
        }
        st.write_pids()?;
        Ok(st)
    }

    fn start(&mut self, i: usize) -> anyhow::Result<()> {
        let s = &mut self.services[i];
        let c = Command::new(service_bin(s.id)?)
            .args(&s.args)
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .spawn()
            .with_context(|| format!("cannot start {}", s.id.binary()))?;
        s.child = Some(c);
        Ok(())
    }

    /// `pids.json` of the run directory: how `trms inject` and the monitor find the services.
    fn write_pids(&self) -> anyhow::Result<()> {
        let pids: Pids = self
            .services
            .iter()
            .filter_map(|s| Some((s.id, s.child.as_ref()?.id())))
            .collect();
        trms_contract::summary::write_json(&self.dir, PIDS_FILE, &pids)?;
        Ok(())
    }

    /// Supervises until the plant ends the run (or `limit` passes): a service that dies is
    /// restarted by the policy; a restarted plant resumes from its checkpoint (realtime).
    pub fn supervise(
        &mut self,
        limit: Duration,
        watch: &mut dyn Watch,
    ) -> anyhow::Result<Supervised> {
        let mut sup = Supervisor::new(self.cfg.stack.supervision);
        let mut events = Vec::new();
        loop {
            if self.started.elapsed() > limit {
                bail!("the run did not finish within {limit:?}; all services stopped");
            }
            for i in 0..self.services.len() {
                let Some(st) = self.exited(i)? else { continue };
                let id = self.services[i].id;
                // A lockstep plant that dies ends the run too: it has no clock to resume on.
                if st.success() || (id == ServiceId::Plant && self.cfg.stack.mode == Mode::Lockstep)
                {
                    self.services[i].finished = true;
                    if id == ServiceId::Plant {
                        if !st.success() {
                            bail!("the lockstep plant died ({st}); the run ended");
                        }
                        return Ok(Supervised {
                            restarts: sup.restarts().clone(),
                            events,
                        });
                    }
                    continue;
                }
                // Exit 2 is a refused configuration (a bad file, no comedilib, no board):
                // restarting cannot help, as systemd's RestartPreventExitStatus=2 knows.
                if st.code() == Some(trms_runtime::service::exit::CONFIG) {
                    bail!("{id} refused its configuration ({st}; its error is above); all services stopped");
                }
                let now = self.started.elapsed().as_nanos() as u64;
                match sup.died(id, now) {
                    Verdict::GiveUp { restarts_in_window } => bail!(
                        "{id} died ({st}) after {restarts_in_window} restarts within {} s; all services stopped",
                        self.cfg.stack.supervision.window_s
                    ),
                    Verdict::Restart { after } => {
                        std::thread::sleep(after);
                        self.start(i)?;
                        self.write_pids()?;
                        // How a monitor attached later knows the restarts before it.
                        trms_contract::summary::write_json(
                            &self.dir,
                            RESTARTS_FILE,
                            sup.restarts(),
                        )?;
                        let ev = RestartEvent {
                            service: id,
                            exit: st.to_string(),
                            at_s: self.started.elapsed().as_secs_f64(),
                        };
                        watch.restarted(&ev);
                        events.push(ev);
                    }
                }
            }
            watch.tick();
            // A dead plant leaves the rotors off until its successor ticks: every ms of
            // polling is one more (a few `waitpid`s per poll cost nothing).
            std::thread::sleep(POLL);
        }
    }

    /// Whether service `i` has exited (and how), reaping it.
    fn exited(&mut self, i: usize) -> anyhow::Result<Option<ExitStatus>> {
        let s = &mut self.services[i];
        if s.finished {
            return Ok(None);
        }
        match &mut s.child {
            Some(c) => Ok(c.try_wait()?),
            None => Ok(None),
        }
    }

    /// After the plant's end: the others stop at its end-of-run marker; give them 10 s.
    /// Every service must have ended with exit code 0. Shared memory is removed.
    pub fn finish(mut self) -> anyhow::Result<()> {
        let grace = Instant::now();
        for i in 0..self.services.len() {
            loop {
                let s = &mut self.services[i];
                let Some(c) = &mut s.child else { break };
                if let Some(st) = c.try_wait()? {
                    if !st.success() && !s.finished {
                        bail!("{} exited with {st}; see {}", s.id, self.dir.display());
                    }
                    s.child = None;
                    break;
                }
                if grace.elapsed() > Duration::from_secs(10) {
                    bail!("{} did not stop after the end of the run", s.id);
                }
                std::thread::sleep(Duration::from_millis(20));
            }
        }
        Ok(())
    }
}
