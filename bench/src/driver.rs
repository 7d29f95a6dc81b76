//! Runs one benchmark variant: the stack's own services (plant, observer, controller; no
//! logger) configured by the [`LoopSpec`], plus its passive subscribers; waits for the
//! plant's bounded run; then runs the raw timer for the same duration; and gathers the
//! services' typed summaries and histograms into one [`LoopRun`]. Every child is killed when
//! the run ends, also on error or panic, and the run's files and shared memory are removed.

use crate::roles::{PassiveSummary, TimerSummary, TIMER_HGRM, TIMER_SUMMARY};
use crate::spec::{LoopSpec, SpecError};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};
use thiserror::Error;
use trms_contract::samples::{CommandV2, EstimateV2, MeasurementV2};
use trms_contract::stack::{StackConfig, Transport, Wait};
use trms_contract::summary::{
    self, ControllerSummary, LatencySummary, ObserverSummary, PlantSummary, SummaryError,
};
use trms_contract::topic::{ServiceId, Topic};
use trms_runtime::transport::message_len;

#[derive(Debug, Error)]
pub enum BenchError {
    #[error(transparent)]
    Spec(#[from] SpecError),
    #[error("{what}: {cause}")]
    Io { what: String, cause: std::io::Error },
    #[error("{role} failed ({status}): {stderr}")]
    Stage {
        role: String,
        status: String,
        stderr: String,
    },
    #[error("{0} did not finish within {1:?}; killed")]
    Timeout(String, Duration),
    #[error(transparent)]
    Summary(#[from] SummaryError),
    #[error(
        "interrupted (SIGINT/SIGTERM); the run's processes were stopped and its files removed"
    )]
    Interrupted,
    #[error(transparent)]
    Ping(#[from] crate::pingpong::PingError),
}

fn io(what: impl Into<String>) -> impl FnOnce(std::io::Error) -> BenchError {
    let what = what.into();
    move |cause| BenchError::Io { what, cause }
}

/// Where the programs are.
#[derive(Debug, Clone)]
pub struct Launcher {
    /// `trms` itself (for the benchmark's own roles: passive subscribers, the raw timer).
    pub trms: PathBuf,
    /// The directory of the service binaries (next to `trms`).
    pub bin_dir: PathBuf,
    /// Set by SIGINT/SIGTERM: the run stops, cleans up, and returns
    /// [`BenchError::Interrupted`].
    pub stop: Arc<AtomicBool>,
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
    pub transport: Transport,
    pub wait: Wait,
    pub rate: f64,
    pub duration_s: f64,
    pub payload_bytes: usize,
    pub message_bytes: BTreeMap<Topic, usize>,
    pub extra_subscribers: usize,
    pub fifo_priority: Option<u8>,
    pub cycles: u64,
    pub cycles_per_s: f64,
    /// Tick schedule to command received by the plant.
    pub e2e_us: LatencySummary,
    /// Sender's publish to receiver's having the sample, per topic.
    pub hop_us: BTreeMap<Topic, LatencySummary>,
    /// Time inside the sender's publish call (building the message and handing it over).
    pub send_us: BTreeMap<Topic, LatencySummary>,
    pub compute_us: BTreeMap<ServiceId, LatencySummary>,
    /// The plant's tick start against its schedule (the loop's own timer).
    pub wake_us: LatencySummary,
    /// The raw timer of the same duration, right after the run (None back-to-back).
    pub raw_timer_us: Option<LatencySummary>,
    /// Ticks whose command did not arrive by the next tick.
    pub deadline_misses: u64,
    /// Raw-timer wake-ups later than one period.
    pub raw_timer_deadline_misses: Option<u64>,
    /// Commands that arrived after their tick had moved on (never applied).
    pub late_commands: u64,
    pub corrupt_messages: u64,
    /// Polling waits that had to fall back to blocking, per wait.
    pub wait_fallbacks: BTreeMap<String, u64>,
    pub fanout: Fanout,
    /// CPU time of all processes of the run (user + system), s, and as a share of the run.
    pub cpu_s: f64,
    pub cpu_share: f64,
}

/// One variant's result and its histograms (`.hgrm` text, by name) for files and plots.
pub struct LoopRun {
    pub result: LoopResult,
    pub hgrm: BTreeMap<String, String>,
}

impl LoopRun {
    /// Writes `summary.json` and one `.hgrm` per histogram into `dir`.
    pub fn write(&self, dir: &Path) -> Result<(), BenchError> {
        std::fs::create_dir_all(dir).map_err(io(format!("create {}", dir.display())))?;
        for (n, text) in &self.hgrm {
            let p = dir.join(format!("{n}.hgrm"));
            std::fs::write(&p, text).map_err(io(format!("write {}", p.display())))?;
        }
        summary::write_json(dir, "summary.json", &self.result)?;
        Ok(())
    }
}

/// The children of a run: killed and reaped on drop; the run's files and shared memory
/// removed.
pub(crate) struct Run {
    kids: Vec<(String, Child)>,
    stop: Arc<AtomicBool>,
    pub(crate) dir: PathBuf,
    pub(crate) cfg: StackConfig,
}

impl Drop for Run {
    fn drop(&mut self) {
        for (_, c) in &mut self.kids {
            let _ = c.kill();
            let _ = c.wait();
        }
        trms_runtime::transport::cleanup(&self.cfg);
        // TRMS_BENCH_KEEP=1 keeps the processes' stderr and raw results for debugging.
        if std::env::var_os("TRMS_BENCH_KEEP").is_none() {
            let _ = std::fs::remove_dir_all(&self.dir);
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
    /// A fresh run directory `<tmp>/<tag>.<pid>.<n>` and the stack configuration `cfg(tag,
    /// dir)` written into it as `stack.toml`.
    pub(crate) fn prepare(
        tag: &str,
        stop: &Arc<AtomicBool>,
        cfg: impl FnOnce(&str, &Path) -> StackConfig,
    ) -> Result<Self, BenchError> {
        let n = RUN_COUNTER.fetch_add(1, Ordering::Relaxed);
        let pid = std::process::id();
        // Short: a Unix socket path holds at most 107 bytes.
        let dir = std::env::temp_dir().join(format!("{tag}.{pid}.{n}"));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).map_err(io("run directory"))?;
        let cfg = cfg(&format!("{pid}x{n}"), &dir);
        std::fs::write(dir.join("stack.toml"), cfg.to_toml_string())
            .map_err(io("write stack.toml"))?;
        if stop.load(Ordering::Relaxed) {
            return Err(BenchError::Interrupted);
        }
        Ok(Run {
            kids: Vec::new(),
            stop: stop.clone(),
            dir,
            cfg,
        })
    }

    pub(crate) fn config_path(&self) -> String {
        self.dir.join("stack.toml").to_string_lossy().into_owned()
    }

    pub(crate) fn spawn(
        &mut self,
        name: &str,
        exe: &Path,
        args: &[String],
    ) -> Result<(), BenchError> {
        let err = std::fs::File::create(self.dir.join(format!("{name}.stderr")))
            .map_err(io("stderr file"))?;
        let c = Command::new(exe)
            .args(args)
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(err)
            .spawn()
            .map_err(io(format!("start {name} ({})", exe.display())))?;
        self.kids.push((name.to_string(), c));
        Ok(())
    }

    /// Waits for `name` to exit (polling, so progress can be shown), at most `timeout`.
    pub(crate) fn wait(
        &mut self,
        name: &str,
        timeout: Duration,
        progress: &mut dyn FnMut(),
    ) -> Result<(), BenchError> {
        let t0 = Instant::now();
        let Some(i) = self.kids.iter().position(|(n, _)| n == name) else {
            return Ok(());
        };
        loop {
            match self.kids[i].1.try_wait() {
                Ok(Some(st)) if st.success() => return Ok(()),
                Ok(Some(st)) => {
                    let text = std::fs::read_to_string(self.dir.join(format!("{name}.stderr")))
                        .unwrap_or_default();
                    let tail: Vec<&str> = text.lines().rev().take(3).collect();
                    return Err(BenchError::Stage {
                        role: name.to_string(),
                        status: st.to_string(),
                        stderr: tail.into_iter().rev().collect::<Vec<_>>().join(" | "),
                    });
                }
                Ok(None) => {}
                Err(e) => return Err(io(format!("wait for {name}"))(e)),
            }
            if t0.elapsed() > timeout {
                return Err(BenchError::Timeout(name.to_string(), timeout));
            }
            if self.stop.load(Ordering::Relaxed) {
                return Err(BenchError::Interrupted);
            }
            progress();
            std::thread::sleep(Duration::from_millis(20));
        }
    }
}

/// Runs one variant. `progress` gets the fraction done (0..1) every few tens of ms.
pub fn run_loop(
    spec: LoopSpec,
    launcher: &Launcher,
    progress: &mut dyn FnMut(f64),
) -> Result<LoopRun, BenchError> {
    spec.validate()?;
    let mut run = Run::prepare("trmsb", &launcher.stop, |tag, dir| {
        spec.stack_config(tag, dir)
    })?;
    let dir = run.dir.clone();
    let c = run.config_path();
    let args = |extra: &[&str]| -> Vec<String> {
        ["--config", &c]
            .iter()
            .chain(extra)
            .map(|s| s.to_string())
            .collect()
    };
    let dur = spec.duration_s.to_string();
    let budget = Duration::from_secs_f64(spec.duration_s * 2.0 + 60.0);
    let cpu0 = cpu_children_s();
    for i in 0..spec.extra_subscribers {
        let max = (spec.duration_s * 2.0 + 60.0).to_string();
        let a = args(&["--index", &i.to_string(), "--max-s", &max]);
        let a: Vec<String> = ["bench".into(), "passive".into()]
            .into_iter()
            .chain(a)
            .collect();
        run.spawn(&format!("extra{i}"), &launcher.trms, &a)?;
    }
    let bin = |s: ServiceId| launcher.bin_dir.join(s.binary());
    run.spawn(
        "controller",
        &bin(ServiceId::Controller),
        &args(&["--scenario", "sine"]),
    )?;
    run.spawn("observer", &bin(ServiceId::Observer), &args(&[]))?;
    run.spawn(
        "plant",
        &bin(ServiceId::Plant),
        &args(&["--scenario", "sine", "--duration", &dur]),
    )?;
    let with_timer = spec.rate_hz > 0.0;
    let total = spec.duration_s * if with_timer { 2.0 } else { 1.0 };
    let t0 = Instant::now();
    let mut tick = || progress((t0.elapsed().as_secs_f64() / total).min(1.0));
    run.wait("plant", budget, &mut tick)?;
    for name in ["observer", "controller"] {
        run.wait(name, Duration::from_secs(15), &mut tick)?;
    }
    for i in 0..spec.extra_subscribers {
        run.wait(&format!("extra{i}"), Duration::from_secs(15), &mut tick)?;
    }
    let cpu_s = cpu_children_s() - cpu0;
    if with_timer {
        let a: Vec<String> = [
            "bench",
            "timer",
            "--period-ns",
            &spec.period_ns().to_string(),
            "--duration",
            &dur,
            "--rt-priority",
            &spec.rt_priority.to_string(),
            "--out",
            &dir.to_string_lossy(),
        ]
        .iter()
        .map(|s| s.to_string())
        .collect();
        run.spawn("timer", &launcher.trms, &a)?;
        run.wait("timer", budget, &mut tick)?;
    }
    progress(1.0);
    let r = gather(&spec, &run.cfg, &dir, with_timer, cpu_s)?;
    drop(run);
    Ok(r)
}

/// The services' histograms under the benchmark's names.
const HGRM: [(&str, &str); 11] = [
    ("e2e", "e2e"),
    ("wake", "wake"),
    ("hop-plant-observer", "hop_measurement"),
    ("hop-observer-controller", "hop_estimate"),
    ("hop-controller-plant", "hop_command"),
    ("send-measurement", "send_measurement"),
    ("send-estimate", "send_estimate"),
    ("send-command", "send_command"),
    ("observer-compute", "compute_observer"),
    ("controller-compute", "compute_controller"),
    ("raw_timer", "raw_timer"),
];

fn gather(
    spec: &LoopSpec,
    cfg: &StackConfig,
    dir: &Path,
    with_timer: bool,
    cpu_s: f64,
) -> Result<LoopRun, BenchError> {
    let plant: PlantSummary = summary::read(dir, 0)?;
    let obs: ObserverSummary = summary::read(dir, 0)?;
    let ctl: ControllerSummary = summary::read(dir, 0)?;
    let timer: Option<TimerSummary> = with_timer
        .then(|| summary::read_json(&dir.join(TIMER_SUMMARY)))
        .transpose()?;
    let mut fan = Fanout::default();
    for i in 0..spec.extra_subscribers {
        let p: PassiveSummary = summary::read_json(&dir.join(PassiveSummary::file_name(i)))?;
        fan.received += p.received.iter().sum::<u64>();
        fan.lost += p.lost.iter().sum::<u64>();
        fan.expected += 3 * plant.ticks;
    }
    // Each sender counts one failed delivery per receiver it could not reach (reported with
    // fan-out only: without passive subscribers a failure is the loop's own, a missed tick).
    if spec.extra_subscribers > 0 {
        fan.send_dropped = plant.send.failed + obs.stage.send.failed + ctl.stage.send.failed;
    }
    let mut hgrm = BTreeMap::new();
    for (file, name) in HGRM {
        let p = dir.join(if file == "raw_timer" {
            TIMER_HGRM.to_string()
        } else {
            format!("{file}.hgrm")
        });
        if let Ok(text) = std::fs::read_to_string(&p) {
            hgrm.insert(name.to_string(), text);
        }
    }
    let result = LoopResult {
        transport: spec.transport,
        wait: spec.wait,
        rate: spec.rate_hz,
        duration_s: spec.duration_s,
        payload_bytes: spec.payload_bytes,
        message_bytes: [
            (Topic::Measurement, message_len::<MeasurementV2>(cfg)),
            (Topic::Estimate, message_len::<EstimateV2>(cfg)),
            (Topic::Command, message_len::<CommandV2>(cfg)),
        ]
        .into(),
        extra_subscribers: spec.extra_subscribers,
        fifo_priority: plant.rt.fifo_priority,
        cycles: plant.ticks,
        cycles_per_s: if plant.loop_s > 0.0 {
            plant.ticks as f64 / plant.loop_s
        } else {
            0.0
        },
        e2e_us: plant.e2e_us,
        hop_us: [
            (Topic::Measurement, obs.stage.hop_us),
            (Topic::Estimate, ctl.stage.hop_us),
            (Topic::Command, plant.hop_us),
        ]
        .into(),
        send_us: [
            (Topic::Measurement, plant.send_us),
            (Topic::Estimate, obs.stage.send_us),
            (Topic::Command, ctl.stage.send_us),
        ]
        .into(),
        compute_us: [
            (ServiceId::Observer, obs.observer_compute_us),
            (ServiceId::Controller, ctl.controller_compute_us),
        ]
        .into(),
        wake_us: plant.wake_late_us,
        raw_timer_us: timer.as_ref().map(|t| t.wake_us),
        deadline_misses: plant.gate.missing,
        raw_timer_deadline_misses: timer.as_ref().map(|t| t.wake_us.deadline_misses),
        late_commands: plant.gate.stale,
        corrupt_messages: plant.corrupt_inputs
            + obs.stage.corrupt_inputs
            + ctl.stage.corrupt_inputs,
        wait_fallbacks: [
            ("plant_tick".to_string(), plant.tick_wait.fallbacks),
            ("plant_command".to_string(), plant.command_wait.fallbacks),
            ("observer".to_string(), obs.stage.wait.fallbacks),
            ("controller".to_string(), ctl.stage.wait.fallbacks),
        ]
        .into(),
        fanout: fan,
        cpu_s,
        cpu_share: if spec.duration_s > 0.0 {
            cpu_s / spec.duration_s
        } else {
            0.0
        },
    };
    Ok(LoopRun { result, hgrm })
}
