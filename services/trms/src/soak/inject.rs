//! Carries out the soak's schedule while the stack runs, from the supervisor's 10 ms tick:
//! nothing here blocks (a stopped process is continued, a file-size limit lifted, a hog ended
//! at a later tick), and every fault is recorded with the moment it was injected.

use super::sample::Sampler;
use super::schedule::{FaultKind, Planned};
use crate::stack::Watch;
use nix::sys::signal::{kill, Signal};
use nix::unistd::Pid;
use serde::Serialize;
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};
use trms_contract::run::{Pids, RestartEvent, PIDS_FILE};
use trms_contract::topic::ServiceId;
use trms_runtime::clock::now_ns;

/// A fault as it was injected.
#[derive(Debug, Clone, Serialize)]
pub struct Injected {
    pub planned: Planned,
    /// Monotonic ns when it was injected.
    pub at_ns: u64,
    pub pid: Option<u32>,
    /// Why it could not be injected (the service was between restarts, ...).
    pub error: Option<String>,
}

/// Something to undo later.
enum Undo {
    Continue(Pid),
    LiftFileLimit(Pid),
    Reap(Child),
}

pub struct Injector {
    run: PathBuf,
    plan: Vec<Planned>,
    next: usize,
    start: Instant,
    pending: Vec<(Instant, Undo)>,
    pub injected: Vec<Injected>,
    pub restarts: Vec<RestartEvent>,
    pub sampler: Sampler,
    progress: indicatif::ProgressBar,
    last_progress: Instant,
    duration_s: f64,
    /// The run's schedule (tick 0), read from the plant's checkpoint while it runs.
    pub t0_ns: Option<u64>,
    /// Monotonic ns at the start (the supervisor's restart times count from about here).
    pub started_ns: u64,
}

fn service_of(k: FaultKind) -> Option<ServiceId> {
    use FaultKind::*;
    Some(match k {
        KillPlant | StopPlant => ServiceId::Plant,
        KillObserver | StopObserver => ServiceId::Observer,
        KillController | StopController => ServiceId::Controller,
        KillLogger | StopLogger | DiskFull => ServiceId::Logger,
        _ => return None,
    })
}

/// Sets the largest file `pid` may write (RLIMIT_FSIZE), as a full disk would stop it.
fn file_limit(pid: Pid, bytes: u64) -> std::io::Result<()> {
    let lim = nix::libc::rlimit {
        rlim_cur: bytes,
        rlim_max: nix::libc::RLIM_INFINITY,
    };
    // SAFETY: prlimit reads `lim` and writes nothing (old limit pointer is null).
    let r = unsafe {
        nix::libc::prlimit(
            pid.as_raw(),
            nix::libc::RLIMIT_FSIZE,
            &lim,
            std::ptr::null_mut(),
        )
    };
    if r == 0 {
        Ok(())
    } else {
        Err(std::io::Error::last_os_error())
    }
}

impl Injector {
    pub fn new(run: PathBuf, plan: Vec<Planned>, sampler: Sampler, duration_s: f64) -> Self {
        let progress = indicatif::ProgressBar::new_spinner();
        Self {
            run,
            plan,
            next: 0,
            start: Instant::now(),
            pending: Vec::new(),
            injected: Vec::new(),
            restarts: Vec::new(),
            sampler,
            progress,
            last_progress: Instant::now(),
            duration_s,
            t0_ns: None,
            started_ns: now_ns(),
        }
    }

    fn pid(&self, s: ServiceId) -> Option<Pid> {
        let pids: Pids = trms_contract::summary::read_json(&self.run.join(PIDS_FILE)).ok()?;
        pids.get(&s).map(|p| Pid::from_raw(*p as i32))
    }

    fn rogue(&self, kind: &str, count: u64) -> std::io::Result<Child> {
        Command::new(std::env::current_exe()?)
            .args([
                "inject",
                "rogue-command",
                kind,
                "--count",
                &count.to_string(),
            ])
            .arg("--run")
            .arg(&self.run)
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
    }

    /// Injects `f` now; what must be undone later goes to `pending`.
    fn inject(&mut self, f: Planned) -> Result<Option<u32>, String> {
        use FaultKind::*;
        let later = Instant::now() + Duration::from_millis(f.duration_ms);
        let target = service_of(f.kind).map(|s| self.pid(s).ok_or(format!("no {s} running")));
        let pid = target.transpose()?;
        let e = |x: nix::Error| x.to_string();
        match f.kind {
            KillPlant | KillObserver | KillController | KillLogger => {
                kill(pid.unwrap_or(Pid::from_raw(0)), Signal::SIGKILL).map_err(e)?
            }
            StopPlant | StopObserver | StopController | StopLogger => {
                let p = pid.unwrap_or(Pid::from_raw(0));
                kill(p, Signal::SIGSTOP).map_err(e)?;
                self.pending.push((later, Undo::Continue(p)));
            }
            DiskFull => {
                let p = pid.unwrap_or(Pid::from_raw(0));
                file_limit(p, 1).map_err(|x| x.to_string())?;
                self.pending.push((later, Undo::LiftFileLimit(p)));
            }
            RogueNan | RogueOutOfRange | RogueStale => {
                let kind = match f.kind {
                    RogueNan => "nan",
                    RogueOutOfRange => "out-of-range",
                    _ => "stale",
                };
                let c = self.rogue(kind, f.count).map_err(|x| x.to_string())?;
                self.pending
                    .push((Instant::now() + Duration::from_secs(30), Undo::Reap(c)));
            }
            CpuHog => {
                for _ in 0..trms_runtime::waiter::cores() {
                    std::thread::spawn(move || {
                        let mut x = 0u64;
                        while Instant::now() < later {
                            x = x.wrapping_mul(6364136223846793005).wrapping_add(1);
                            std::hint::black_box(x);
                        }
                    });
                }
            }
            // In the configuration's [stack.io_faults] windows from the start: noted only.
            RigRead | RigWrite => {}
        }
        Ok(pid.map(|p| p.as_raw() as u32))
    }

    fn undo_due(&mut self) {
        let now = Instant::now();
        let mut keep = Vec::new();
        for (at, u) in std::mem::take(&mut self.pending) {
            match u {
                Undo::Reap(mut c) => match c.try_wait() {
                    Ok(Some(_)) => {}
                    _ if now >= at => {
                        let _ = c.kill();
                        let _ = c.wait();
                    }
                    _ => keep.push((at, Undo::Reap(c))),
                },
                u if now < at => keep.push((at, u)),
                Undo::Continue(p) => {
                    let _ = kill(p, Signal::SIGCONT);
                }
                Undo::LiftFileLimit(p) => {
                    let _ = file_limit(p, nix::libc::RLIM_INFINITY);
                }
            }
        }
        self.pending = keep;
    }

    fn show_progress(&mut self) {
        if self.last_progress.elapsed() < Duration::from_secs(1) {
            return;
        }
        self.last_progress = Instant::now();
        let c = crate::soak::live_counters(&self.run);
        if let Some((_, _, t0)) = c {
            self.t0_ns.get_or_insert(t0);
        }
        self.progress.set_message(format!(
            "{:.0}/{:.0} s, {} faults of {}, {} safe-state episodes, {} restarts, worst detection {} ticks",
            self.start.elapsed().as_secs_f64(),
            self.duration_s,
            self.injected.len(),
            self.plan.len(),
            c.map_or(0, |c| c.0),
            self.restarts.len(),
            c.map_or(0, |c| c.1)
        ));
        self.progress.tick();
    }

    /// Ends every fault still in force (the run ended, or failed).
    pub fn finish(&mut self) {
        for (_, u) in self.pending.drain(..) {
            match u {
                Undo::Continue(p) => {
                    let _ = kill(p, Signal::SIGCONT);
                }
                Undo::LiftFileLimit(p) => {
                    let _ = file_limit(p, nix::libc::RLIM_INFINITY);
                }
                Undo::Reap(mut c) => {
                    let _ = c.kill();
                    let _ = c.wait();
                }
            }
        }
        self.progress.finish_and_clear();
    }
}

impl Drop for Injector {
    fn drop(&mut self) {
        self.finish();
    }
}

impl Watch for Injector {
    fn tick(&mut self) {
        self.undo_due();
        let t = self.start.elapsed().as_secs_f64();
        while self.next < self.plan.len() && self.plan[self.next].at_s <= t {
            let f = self.plan[self.next];
            self.next += 1;
            let at_ns = now_ns();
            let (pid, error) = match self.inject(f) {
                Ok(p) => (p, None),
                Err(e) => (None, Some(e)),
            };
            self.injected.push(Injected {
                planned: f,
                at_ns,
                pid,
                error,
            });
        }
        self.sampler.tick(&self.run);
        self.show_progress();
    }

    fn restarted(&mut self, ev: &RestartEvent) {
        self.restarts.push(ev.clone());
    }
}
