//! Runs one benchmark variant: starts the stage processes (observer, controller, passive
//! subscribers, then the plant), waits for the plant's bounded run, then runs the raw timer
//! for the same duration, and gathers every stage's histograms into one [`LoopRun`]. Every
//! child is killed when the run ends, also on error or panic, and the run's sockets,
//! rendezvous files and iceoryx2 resources are removed.

use crate::spec::{LoopSpec, SpecError};
use crate::stages::{read_result, Role};
use crate::transport::Hop;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};
use thiserror::Error;
use trms_ipc::timing::{Latency, LatencySummary};

#[derive(Debug, Error)]
pub enum BenchError {
    #[error(transparent)]
    Spec(#[from] SpecError),
    #[error("{what}: {source}")]
    Io {
        what: String,
        #[source]
        source: std::io::Error,
    },
    #[error("stage {role} failed ({status}): {stderr}")]
    Stage {
        role: String,
        status: String,
        stderr: String,
    },
    #[error("stage {0} did not finish within {1:?}; killed")]
    Timeout(String, Duration),
    #[error("results: {0}")]
    Results(String),
    #[error(
        "interrupted (SIGINT/SIGTERM); the run's processes were stopped and its files removed"
    )]
    Interrupted,
}

fn io(what: impl Into<String>) -> impl FnOnce(std::io::Error) -> BenchError {
    let what = what.into();
    move |source| BenchError::Io { what, source }
}

/// How to start a stage process: `exe args... --role ROLE --spec JSON`.
#[derive(Debug, Clone)]
pub struct Launcher {
    pub exe: PathBuf,
    pub args: Vec<String>,
    /// Set by SIGINT/SIGTERM ([`trms_ipc::cli::stop_flag`]): the run stops, cleans up, and
    /// returns [`BenchError::Interrupted`].
    pub stop: std::sync::Arc<std::sync::atomic::AtomicBool>,
}

/// Passive-subscriber delivery over the whole run.
#[derive(Debug, Clone, Copy, Default, Serialize, Deserialize)]
pub struct Fanout {
    /// Samples the passive subscribers should have got (cycles x 3 topics x subscribers).
    pub expected: u64,
    pub received: u64,
    /// Seq gaps the passive subscribers saw.
    pub lost: u64,
    /// Deliveries the senders could not make (full queue, failed loan).
    pub send_dropped: u64,
}

/// The JSON summary of one variant.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct LoopResult {
    pub transport: String,
    pub wait: String,
    pub rate: f64,
    pub duration_s: f64,
    pub payload_bytes: usize,
    pub message_bytes: BTreeMap<String, usize>,
    pub extra_subscribers: usize,
    pub cycles: u64,
    pub cycles_per_s: f64,
    /// Tick schedule to command received by the plant.
    pub e2e_us: LatencySummary,
    /// Sender's publish to receiver's having the sample, per topic.
    pub hop_us: BTreeMap<String, LatencySummary>,
    /// Time inside the sender's publish call (building the message and handing it over).
    pub send_us: BTreeMap<String, LatencySummary>,
    pub compute_us: BTreeMap<String, LatencySummary>,
    /// The plant's tick start against its schedule (the loop's own timer).
    pub wake_us: LatencySummary,
    /// The raw timer of the same duration, right after the run (None back-to-back).
    pub raw_timer_us: Option<LatencySummary>,
    /// Ticks whose command did not arrive within the period.
    pub deadline_misses: u64,
    /// Raw-timer wake-ups later than one period.
    pub raw_timer_deadline_misses: Option<u64>,
    /// Commands that arrived after their tick gave up (recorded in e2e, never applied).
    pub late_commands: u64,
    pub corrupt_messages: u64,
    /// Timed/hybrid waits that had to fall back to blocking, per stage.
    pub wait_fallbacks: BTreeMap<String, u64>,
    pub fanout: Fanout,
    /// CPU time of all stage processes (user + system), s, and as a share of the run.
    pub cpu_s: f64,
    pub cpu_share: f64,
}

/// One variant's result and its histograms (for `.hgrm` files and plots).
pub struct LoopRun {
    pub result: LoopResult,
    pub hist: BTreeMap<String, Latency>,
}

impl LoopRun {
    /// Writes `summary.json` and one `.hgrm` per histogram into `dir`.
    pub fn write(&self, dir: &Path) -> Result<(), BenchError> {
        std::fs::create_dir_all(dir).map_err(io(format!("create {}", dir.display())))?;
        for (n, l) in &self.hist {
            let p = dir.join(format!("{n}.hgrm"));
            l.write_hgrm(&p)
                .map_err(io(format!("write {}", p.display())))?;
        }
        let p = dir.join("summary.json");
        std::fs::write(
            &p,
            serde_json::to_string_pretty(&self.result)
                .map_err(|e| BenchError::Results(e.to_string()))?
                + "\n",
        )
        .map_err(io(format!("write {}", p.display())))
    }
}

/// The children of a run: killed and reaped on drop; the run's files removed.
struct Run {
    kids: Vec<(String, Child)>,
    stop: std::sync::Arc<std::sync::atomic::AtomicBool>,
    rendezvous: PathBuf,
    prefix: String,
}

impl Drop for Run {
    fn drop(&mut self) {
        for (_, c) in &mut self.kids {
            let _ = c.kill();
            let _ = c.wait();
        }
        let ice = crate::transport::ice_config(&self.prefix);
        let _ = trms_ipc::ports::cleanup(&ice, Duration::from_millis(200));
        trms_ipc::ports::remove_run_leftovers(&ice);
        // TRMS_BENCH_KEEP=1 keeps the stages' stderr and raw results for debugging.
        if std::env::var_os("TRMS_BENCH_KEEP").is_none() {
            let _ = std::fs::remove_dir_all(&self.rendezvous);
        }
    }
}

fn cpu_children_s() -> f64 {
    use nix::sys::resource::{getrusage, UsageWho};
    getrusage(UsageWho::RUSAGE_CHILDREN)
        .map(|u| {
            let t = |tv: nix::sys::time::TimeVal| tv.tv_sec() as f64 + tv.tv_usec() as f64 / 1e6;
            t(u.user_time()) + t(u.system_time())
        })
        .unwrap_or(0.0)
}

static RUN_COUNTER: AtomicU64 = AtomicU64::new(0);

impl Run {
    fn spawn(&mut self, l: &Launcher, spec: &LoopSpec, role: Role) -> Result<(), BenchError> {
        let name = role.name();
        let json = serde_json::to_string(spec).map_err(|e| BenchError::Results(e.to_string()))?;
        let err = std::fs::File::create(self.rendezvous.join(format!("{name}.stderr")))
            .map_err(io("stage stderr file"))?;
        let c = Command::new(&l.exe)
            .args(&l.args)
            .args(["--role", &name, "--spec", &json])
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(err)
            .spawn()
            .map_err(io(format!("start {} ({})", name, l.exe.display())))?;
        self.kids.push((name, c));
        Ok(())
    }

    /// Waits for `role` to exit (polling, so progress can be shown), at most `timeout`.
    fn wait(
        &mut self,
        role: &str,
        timeout: Duration,
        progress: &mut dyn FnMut(),
    ) -> Result<(), BenchError> {
        let t0 = Instant::now();
        let i = self
            .kids
            .iter()
            .position(|(n, _)| n == role)
            .ok_or_else(|| BenchError::Results(format!("no stage {role}")))?;
        loop {
            match self.kids[i].1.try_wait() {
                Ok(Some(st)) => {
                    if st.success() {
                        return Ok(());
                    }
                    let text =
                        std::fs::read_to_string(self.rendezvous.join(format!("{role}.stderr")))
                            .unwrap_or_default();
                    let tail: Vec<&str> = text.lines().rev().take(3).collect();
                    return Err(BenchError::Stage {
                        role: role.to_string(),
                        status: st.to_string(),
                        stderr: tail.into_iter().rev().collect::<Vec<_>>().join(" | "),
                    });
                }
                Ok(None) => {}
                Err(e) => return Err(io(format!("wait for {role}"))(e)),
            }
            if t0.elapsed() > timeout {
                return Err(BenchError::Timeout(role.to_string(), timeout));
            }
            if self.stop.load(Ordering::Relaxed) {
                return Err(BenchError::Interrupted);
            }
            progress();
            std::thread::sleep(Duration::from_millis(20));
        }
    }
}

/// Runs one variant. `spec.prefix` and `spec.rendezvous` are chosen here (unique per run).
/// `progress` gets the fraction done (0..1) every few tens of milliseconds.
pub fn run_loop(
    mut spec: LoopSpec,
    launcher: &Launcher,
    progress: &mut dyn FnMut(f64),
) -> Result<LoopRun, BenchError> {
    spec.validate()?;
    let n = RUN_COUNTER.fetch_add(1, Ordering::Relaxed);
    let pid = std::process::id();
    // Short: a Unix socket path holds at most 107 bytes.
    spec.rendezvous = std::env::temp_dir().join(format!("trmsb.{pid}.{n}"));
    spec.prefix = format!("trmsb{pid}x{n}_");
    let _ = std::fs::remove_dir_all(&spec.rendezvous);
    std::fs::create_dir_all(&spec.rendezvous).map_err(io("rendezvous directory"))?;
    if launcher.stop.load(Ordering::Relaxed) {
        return Err(BenchError::Interrupted);
    }
    let mut run = Run {
        kids: Vec::new(),
        stop: launcher.stop.clone(),
        rendezvous: spec.rendezvous.clone(),
        prefix: spec.prefix.clone(),
    };
    let mut roles = vec![Role::Observer, Role::Controller];
    roles.extend((0..spec.extra_subscribers).map(Role::Passive));
    let cpu0 = cpu_children_s();
    for r in &roles {
        run.spawn(launcher, &spec, *r)?;
    }
    run.spawn(launcher, &spec, Role::Plant)?;
    let with_timer = spec.rate_hz > 0.0;
    let total = spec.duration_s * if with_timer { 2.0 } else { 1.0 };
    let t0 = Instant::now();
    let mut tick = || progress((t0.elapsed().as_secs_f64() / total).min(1.0));
    let budget = Duration::from_secs_f64(spec.duration_s + 60.0);
    run.wait("plant", budget, &mut tick)?;
    for r in &roles {
        run.wait(&r.name(), Duration::from_secs(15), &mut tick)?;
    }
    let cpu_s = cpu_children_s() - cpu0;
    if with_timer {
        run.spawn(launcher, &spec, Role::Timer)?;
        run.wait("timer", budget, &mut tick)?;
    }
    progress(1.0);
    let r = gather(&spec, &roles, with_timer, cpu_s)?;
    drop(run);
    Ok(r)
}

fn gather(
    spec: &LoopSpec,
    roles: &[Role],
    with_timer: bool,
    cpu_s: f64,
) -> Result<LoopRun, BenchError> {
    let e = BenchError::Results;
    let (plant, mut ph) = read_result(spec, Role::Plant).map_err(e)?;
    let (obs, mut oh) = read_result(spec, Role::Observer).map_err(e)?;
    let (ctl, mut ch) = read_result(spec, Role::Controller).map_err(e)?;
    let c = |r: &crate::stages::StageResult, k: &str| r.counters.get(k).copied().unwrap_or(0);
    let take = |h: &mut BTreeMap<String, Latency>, k: &str| {
        h.remove(k)
            .ok_or_else(|| BenchError::Results(format!("histogram {k} missing")))
    };
    let mut hist = BTreeMap::new();
    hist.insert("e2e".to_string(), take(&mut ph, "e2e")?);
    hist.insert(
        "hop_measurement".to_string(),
        take(&mut oh, "hop_measurement")?,
    );
    hist.insert("hop_estimate".to_string(), take(&mut ch, "hop_estimate")?);
    hist.insert("hop_command".to_string(), take(&mut ph, "hop_command")?);
    hist.insert("wake".to_string(), take(&mut ph, "wake")?);
    hist.insert(
        "send_measurement".to_string(),
        take(&mut ph, "send_measurement")?,
    );
    hist.insert("send_estimate".to_string(), take(&mut oh, "send")?);
    hist.insert("send_command".to_string(), take(&mut ch, "send")?);
    hist.insert("compute_observer".to_string(), take(&mut oh, "compute")?);
    hist.insert("compute_controller".to_string(), take(&mut ch, "compute")?);
    let mut raw_missed = None;
    if with_timer {
        let (_, mut th) = read_result(spec, Role::Timer).map_err(e)?;
        let t = take(&mut th, "wake")?;
        raw_missed = Some(t.deadline_misses);
        hist.insert("raw_timer".to_string(), t);
    }
    let mut fan = Fanout::default();
    let cycles = c(&plant, "cycles");
    for r in roles.iter().filter(|r| matches!(r, Role::Passive(_))) {
        let (p, _) = read_result(spec, *r).map_err(e)?;
        for hop in Hop::ALL {
            fan.received += c(&p, &format!("received_{}", hop.name()));
            fan.lost += c(&p, &format!("lost_{}", hop.name()));
        }
        fan.expected += 3 * cycles;
    }
    // Each sender counts one drop per receiver it could not reach (reported with fan-out only:
    // without passive subscribers a drop is the loop's own, already a missed tick).
    fan.send_dropped = if spec.extra_subscribers > 0 {
        c(&plant, "send_dropped") + c(&obs, "send_dropped") + c(&ctl, "send_dropped")
    } else {
        0
    };
    let s = |k: &str| hist.get(k).map(|l| l.summary()).unwrap_or_default();
    let elapsed = c(&plant, "elapsed_ns") as f64 / 1e9;
    let result = LoopResult {
        transport: spec.transport.name().into(),
        wait: spec.wait.name().into(),
        rate: spec.rate_hz,
        duration_s: spec.duration_s,
        payload_bytes: spec.payload_bytes,
        message_bytes: Hop::ALL
            .iter()
            .map(|h| (h.name().to_string(), crate::stages::message_len(spec, *h)))
            .collect(),
        extra_subscribers: spec.extra_subscribers,
        cycles,
        cycles_per_s: if elapsed > 0.0 {
            cycles as f64 / elapsed
        } else {
            0.0
        },
        e2e_us: s("e2e"),
        hop_us: Hop::ALL
            .iter()
            .map(|h| (h.name().to_string(), s(&format!("hop_{}", h.name()))))
            .collect(),
        send_us: Hop::ALL
            .iter()
            .map(|h| (h.name().to_string(), s(&format!("send_{}", h.name()))))
            .collect(),
        compute_us: [
            ("observer", s("compute_observer")),
            ("controller", s("compute_controller")),
        ]
        .into_iter()
        .map(|(k, v)| (k.to_string(), v))
        .collect(),
        wake_us: s("wake"),
        raw_timer_us: with_timer.then(|| s("raw_timer")),
        deadline_misses: c(&plant, "missing"),
        raw_timer_deadline_misses: raw_missed,
        late_commands: c(&plant, "late"),
        corrupt_messages: c(&plant, "corrupt") + c(&obs, "corrupt") + c(&ctl, "corrupt"),
        wait_fallbacks: [("plant", &plant), ("observer", &obs), ("controller", &ctl)]
            .into_iter()
            .map(|(n, r)| (n.to_string(), c(r, "fallbacks")))
            .collect(),
        fanout: fan,
        cpu_s,
        cpu_share: if spec.duration_s > 0.0 {
            cpu_s / spec.duration_s
        } else {
            0.0
        },
    };
    Ok(LoopRun { result, hist })
}
