//! `trms run`: the control loop as four processes over shared memory.
//!
//! Starts the logger, controller and observer, then the plant (which waits until the loop is
//! wired), supervises them, stops whatever is left, joins the services' typed summaries with
//! the logger's trajectory, and writes the fault report and the plots. Every run gets its
//! own iceoryx2 prefix and instance name, so runs (and tests) can go side by side; what dead
//! processes left in shared memory is cleaned up.

use super::sim::simulate_rows_to_plots;
use crate::stack::{Stack, Watch};
use anyhow::{bail, Context};
use clap::Args;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};
use trms_contract::run::{
    FaultSummary, LoggerBrief, PlantBrief, RestartEvent, RunLatency, RunSummary, STACK_FILE,
};
use trms_contract::stack::{Mode, StackConfig};
use trms_contract::summary::{
    self, ControllerSummary, LoggerSummary, ObserverSummary, PlantSummary, ServiceSummary,
};
use trms_contract::topic::ServiceId;
use trms_core::control::LawKind;
use trms_core::scenario::{Scenario, ScenarioName};
use trms_core::sim::TrajectoryRow;

#[derive(Args)]
pub struct RunArgs {
    #[arg(long, value_enum)]
    scenario: ScenarioName,
    #[arg(long, value_enum, default_value = "smdo-smc")]
    controller: LawKind,
    /// realtime (ticks at the configured rate) or lockstep (as fast as the loop goes).
    #[arg(long, value_enum)]
    mode: Option<Mode>,
    #[arg(long, allow_negative_numbers = true)]
    duration: Option<f64>,
    /// Stack configuration (TOML: the `trms config` sections plus `[stack]`).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Run directory (default: runs/<scenario>-<mode>-<pid>).
    #[arg(long)]
    out: Option<PathBuf>,
    #[arg(long)]
    json: bool,
}

/// A run, decided before anything starts.
pub struct Plan {
    pub cfg: StackConfig,
    pub out: PathBuf,
    pub scenario: ScenarioName,
    pub law: LawKind,
    pub duration_s: f64,
}

impl Plan {
    /// The run's configuration: `cfg` with this run's own instance, prefix and log directory
    /// (and `mode`, if given), written into the run directory for the services and tools.
    pub fn new(
        mut cfg: StackConfig,
        mode: Option<Mode>,
        scenario: ScenarioName,
        law: LawKind,
        duration: Option<f64>,
        out: Option<PathBuf>,
    ) -> anyhow::Result<Self> {
        if let Some(m) = mode {
            cfg.stack.mode = m;
        }
        if let Some(d) = duration {
            if !(d.is_finite() && d > 0.0) {
                bail!("duration must be positive and finite, got {d}");
            }
        }
        let pid = std::process::id();
        let out = out.unwrap_or_else(|| {
            PathBuf::from(format!(
                "runs/{}-{}-{pid}",
                scenario.name(),
                cfg.stack.mode.name()
            ))
        });
        std::fs::create_dir_all(&out)
            .with_context(|| format!("cannot create {}", out.display()))?;
        let out = out.canonicalize()?;
        cfg.stack.instance = format!("run{pid}");
        cfg.stack.iceoryx_prefix = format!("trms{pid}_");
        cfg.stack.log_dir = out.to_string_lossy().into_owned();
        if cfg.stack.transport.is_socket() && cfg.stack.socket_dir.is_empty() {
            cfg.stack.socket_dir = format!("/tmp/trms-run{pid}");
        }
        cfg.validate()?;
        std::fs::write(out.join(STACK_FILE), cfg.to_toml_string())?;
        let duration_s = duration.unwrap_or(Scenario::new(scenario, &cfg.core.model()?).duration_s);
        Ok(Self {
            cfg,
            out,
            scenario,
            law,
            duration_s,
        })
    }

    fn service_args(&self) -> BTreeMap<ServiceId, Vec<String>> {
        let (scenario, law) = (
            self.scenario.name().to_string(),
            self.law.name().to_string(),
        );
        [
            (
                ServiceId::Controller,
                vec![
                    "--scenario".into(),
                    scenario.clone(),
                    "--controller".into(),
                    law,
                ],
            ),
            (
                ServiceId::Plant,
                vec![
                    "--scenario".into(),
                    scenario,
                    "--duration".into(),
                    self.duration_s.to_string(),
                ],
            ),
        ]
        .into()
    }

    pub fn title(&self) -> String {
        format!(
            "{} / {} ({})",
            self.scenario.name(),
            self.law.name(),
            self.cfg.stack.mode.name()
        )
    }
}

/// Runs the stack of `plan` to its end under supervision, then joins the services'
/// summaries and the trajectory: `summary.json`, `faults.md`, the plots.
pub fn execute(
    plan: &Plan,
    watch: &mut dyn Watch,
) -> anyhow::Result<(RunSummary, Vec<TrajectoryRow>)> {
    let start = Instant::now();
    let (cfg, out) = (&plan.cfg, &plan.out);
    let mut stack = Stack::launch(cfg, &out.join(STACK_FILE), out, &plan.service_args())?;
    let slowdown = if cfg.stack.mode == Mode::Lockstep {
        1.0
    } else {
        2.0
    };
    let limit = Duration::from_secs_f64(plan.duration_s * slowdown + 30.0);
    let sup = stack.supervise(limit, watch)?;
    stack.finish()?;
    let (rows, segments) = read_trajectory(out)?;
    let mut summary = gather(cfg, out, &rows, segments, sup)?;
    summary.scenario = plan.scenario.name().to_string();
    summary.controller = plan.law.name().to_string();
    summary.wall_s = start.elapsed().as_secs_f64();
    summary::write_json(out, "summary.json", &summary)?;
    simulate_rows_to_plots(out, &plan.title(), &rows)?;
    crate::plot::latency(
        &out.join("latency.png"),
        &format!("{}: latency percentiles", plan.title()),
        &latency_curves(out),
    )?;
    Ok((summary, rows))
}

/// The progress display of `trms run`.
struct Spinner(indicatif::ProgressBar);

impl Watch for Spinner {
    fn tick(&mut self) {
        self.0.tick();
    }
    fn restarted(&mut self, ev: &RestartEvent) {
        self.0
            .println(format!("restarted {} ({})", ev.service, ev.exit));
    }
}

pub fn run(a: RunArgs) -> anyhow::Result<()> {
    let cfg = match &a.config {
        Some(p) => StackConfig::load(p)?,
        None => StackConfig::default(),
    };
    let plan = Plan::new(
        cfg,
        a.mode,
        a.scenario,
        a.controller,
        a.duration,
        a.out.clone(),
    )?;
    let bar = indicatif::ProgressBar::new_spinner();
    bar.set_message(format!(
        "{} , {} s simulated",
        plan.title(),
        plan.duration_s
    ));
    let mut spin = Spinner(bar);
    let (summary, _) = execute(&plan, &mut spin)?;
    spin.0.finish_and_clear();
    if a.json {
        println!("{}", serde_json::to_string_pretty(&summary)?);
    } else {
        print_human(&summary, &plan.title());
    }
    Ok(())
}

/// Every segment of the logger's trajectory (trajectory.csv, then trajectory.1.csv after a
/// restart, ...), in seq order, and how many segments there were.
pub fn read_trajectory(out: &Path) -> anyhow::Result<(Vec<TrajectoryRow>, u32)> {
    let mut rows: Vec<TrajectoryRow> = Vec::new();
    let mut segments = 0;
    for n in 0.. {
        let traj = out.join(trms_contract::run::segment_file("trajectory.csv", n));
        if !traj.exists() {
            break;
        }
        segments += 1;
        let text = std::fs::read(&traj)?;
        let mut rd = csv::Reader::from_reader(whole_lines(&text));
        for r in rd.deserialize() {
            match r {
                Ok(r) => rows.push(r),
                Err(_) => break, // damaged: nothing after it is trusted
            }
        }
    }
    rows.sort_by_key(|r| r.seq);
    Ok((rows, segments))
}

/// A logger file up to its last newline. A killed logger may leave its last line cut short,
/// possibly right after a comma (then it even has all its fields): only whole lines count.
fn whole_lines(text: &[u8]) -> &[u8] {
    &text[..text.iter().rposition(|b| *b == b'\n').map_or(0, |i| i + 1)]
}

/// The ticks every logger segment said it lost (`lost-ticks.csv`, `lost-ticks.1.csv`, ...),
/// as inclusive ranges.
pub fn read_lost_ticks(out: &Path) -> anyhow::Result<Vec<(u64, u64)>> {
    let mut ranges = Vec::new();
    for n in 0.. {
        let path = out.join(trms_contract::run::segment_file(
            trms_contract::run::LOST_TICKS_FILE,
            n,
        ));
        // Segments are numbered by the trajectory: a segment may lack this file (older logs).
        if !out
            .join(trms_contract::run::segment_file("trajectory.csv", n))
            .exists()
        {
            break;
        }
        let Ok(text) = std::fs::read(&path) else {
            continue;
        };
        for r in csv::Reader::from_reader(whole_lines(&text)).deserialize() {
            let (a, b): (u64, u64) = r.with_context(|| format!("{}", path.display()))?;
            ranges.push((a, b));
        }
    }
    Ok(ranges)
}

fn read_summary<S: ServiceSummary>(out: &Path, segment: u32) -> anyhow::Result<S> {
    summary::read(out, segment).with_context(|| {
        format!(
            "the {} left no summary: did it fail? (see {})",
            S::SERVICE,
            out.display()
        )
    })
}

/// Joins the services' summaries, the trajectory and the supervisor's record.
pub fn gather(
    cfg: &StackConfig,
    out: &Path,
    rows: &[TrajectoryRow],
    segments: u32,
    sup: crate::stack::Supervised,
) -> anyhow::Result<RunSummary> {
    let plant: PlantSummary = read_summary(out, 0)?;
    let obs: ObserverSummary = read_summary(out, 0)?;
    let ctl: ControllerSummary = read_summary(out, 0)?;
    // The last logger's accounting (a killed logger leaves no summary).
    let log: Option<LoggerSummary> = segments
        .checked_sub(1)
        .and_then(|s| summary::read(out, s).ok());
    let dt = cfg.core.loop_.dt();
    let indices = {
        let c = &cfg.core;
        let mut acc = trms_core::indices::IndexAccumulator::new(
            dt,
            (c.indices.sample_period_s / dt).round() as u64,
            c.indices.settle_window_s,
            c.actuator.duty_min,
            c.actuator.duty_max,
        );
        for r in rows {
            use trms_core::Axes;
            acc.push(
                r.seq,
                Axes::new(r.ref_raw_h, r.ref_raw_v),
                Axes::new(r.a_h_true, r.a_v_true),
                Axes::new(r.u_h, r.u_v),
            );
        }
        acc.finish()
    };
    let report = crate::faults::report(&plant.episodes, rows, dt);
    std::fs::write(out.join("faults.md"), &report.markdown)?;
    // A plot that cannot be drawn costs the plot, not the run's report.
    if !report.curves.is_empty() {
        if let Err(e) = crate::plot::recoveries(
            &out.join("faults.png"),
            "recovery after each safe-state episode",
            &report.curves,
        ) {
            eprintln!("warning: {e:#}");
        }
    }
    let g = plant.gate;
    Ok(RunSummary {
        scenario: String::new(),
        controller: String::new(),
        mode: cfg.stack.mode,
        cycles: plant.ticks,
        cycles_per_s: plant.ticks as f64 / plant.loop_s,
        deadline_misses: plant.e2e_us.deadline_misses,
        error_index: indices.error_index,
        control_index: indices.control_index,
        chattering: indices.chattering,
        latency_us: RunLatency {
            e2e: plant.e2e_us,
            wake: plant.wake_late_us,
            observer_compute: obs.observer_compute_us,
            levant_compute: obs.levant_compute_us,
            controller_compute: ctl.controller_compute_us,
            hop_plant_observer: obs.stage.hop_us,
            hop_observer_controller: ctl.stage.hop_us,
            hop_controller_plant: plant.hop_us,
        },
        plant: PlantBrief {
            missing_commands: g.missing,
            first_missing_seq: plant.first_missing_seq,
            stale_commands: g.stale,
            invalid_commands: g.invalid,
            safe_state_entries: g.safe_entries,
        },
        logger: LoggerBrief {
            received: rows.len() as u64,
            missed: plant.ticks.saturating_sub(rows.len() as u64),
            segments,
            measurement: log.as_ref().map(|l| l.measurement),
            estimate: log.as_ref().map(|l| l.estimate),
            command: log.as_ref().map(|l| l.command),
            rows_unwritten: log.as_ref().map(|l| l.rows_unwritten),
            binlog_unwritten: log.as_ref().map(|l| l.binlog_unwritten),
        },
        faults: FaultSummary {
            safe_state_entries: g.safe_entries,
            max_detection_ticks: g.max_detection,
            invalid_commands_rejected: g.invalid,
            stale_commands_rejected: g.stale,
            invalid_commands_applied: g.invalid_applied,
            io_read_failures: plant.io_read_failures,
            io_write_failures: plant.io_write_failures,
            restarts: sup.restarts,
            plant_resumes: plant.resumes,
            events: sup.events,
            episodes: report.per_episode.len(),
            detection_ticks: report.detection,
            recovery_s: report.recovery,
            per_episode: report.per_episode,
        },
        fifo_priority: plant.rt.fifo_priority,
        wall_s: 0.0,
        run_dir: out.to_path_buf(),
    })
}

fn latency_curves(out: &Path) -> Vec<crate::plot::Curve> {
    [
        "e2e",
        "wake",
        "hop-plant-observer",
        "hop-observer-controller",
        "hop-controller-plant",
        "observer-compute",
        "controller-compute",
    ]
    .iter()
    .map(|n| {
        (
            n.to_string(),
            crate::plot::read_hgrm(&out.join(format!("{n}.hgrm"))),
        )
    })
    .filter(|(_, v)| !v.is_empty())
    .collect()
}

fn print_human(s: &RunSummary, title: &str) {
    println!("{title}: {} cycles in {:.1} s wall", s.cycles, s.wall_s);
    println!(
        "  error index h {:.2} v {:.2}",
        s.error_index.h, s.error_index.v
    );
    let l = &s.latency_us;
    for (k, v) in [
        ("e2e", &l.e2e),
        ("wake", &l.wake),
        ("observer_compute", &l.observer_compute),
        ("levant_compute", &l.levant_compute),
        ("controller_compute", &l.controller_compute),
    ] {
        println!(
            "  {k:<20} p50 {:>8.1} us  p99 {:>8.1} us  max {:>9.1} us",
            v.p50, v.p99, v.max
        );
    }
    println!(
        "  deadline misses {}, logger missed {}",
        s.deadline_misses, s.logger.missed
    );
    println!("  wrote {}", s.run_dir.display());
}
