//! `trms replay RUN_DIR`: re-runs the observer and controller over a recorded run (see
//! [`crate::replay`]); with the run's own configuration it says whether every command is bit
//! for bit the recorded one, or names the first tick that differs and why; with another
//! `--config` or `--controller` it is a what-if, written as a CSV and a plot.

use crate::replay::{self, Divergence, Replayer, Streamed};
use anyhow::Context;
use clap::Args;
use serde::Serialize;
use std::path::PathBuf;
use std::time::Instant;
use trms_contract::run::{RunSummary, STACK_FILE};
use trms_contract::stack::{PlanSolve, StackConfig};
use trms_contract::summary::read_json;
use trms_core::control::LawKind;
use trms_core::scenario::{Scenario, ScenarioName};

#[derive(Args)]
pub struct ReplayArgs {
    /// A run directory (`trms run --out`, or a deployment's log directory).
    run: PathBuf,
    /// Another stack configuration to replay with (a what-if); default: the run's stack.toml.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Another control law (a what-if); default: the run's.
    #[arg(long, value_enum)]
    controller: Option<LawKind>,
    /// The run's scenario, where its summary.json does not say (a killed run, a deployment).
    #[arg(long, value_enum)]
    scenario: Option<ScenarioName>,
    /// Directory for replay.csv and replay.png (default: RUN_DIR/replay).
    #[arg(long)]
    out: Option<PathBuf>,
    #[arg(long)]
    json: bool,
}

#[derive(Serialize)]
struct Report {
    ticks: u64,
    /// Commands recomputed and compared with the recorded ones.
    compared: u64,
    estimates_compared: u64,
    identical: bool,
    first_divergence: Option<Divergence>,
    what_if: bool,
    scenario: String,
    controller: String,
    segments: u32,
    /// Replayed as read, front to back; false: a topic's seqs fall somewhere in the log (a
    /// restart's overlap), or a sample came more than `replay::WINDOW_TICKS` ticks late, so
    /// it was read into memory and sorted first.
    streamed: bool,
    /// The most frames held at once while streaming (waiting for their tick's other topics).
    held_frames_peak: Option<usize>,
    damaged_frames: u64,
    truncated_tail_bytes: u64,
    /// Commands on the command topic that the controller did not compute (rogue publishers).
    foreign_commands: u64,
    /// Estimates whose measurement the log lacks (the observer had it; the logger did not).
    unreplayable: u64,
    replay_s: f64,
    /// Simulated time replayed per wall-clock time.
    speed_x: f64,
}

pub fn run(a: ReplayArgs) -> anyhow::Result<()> {
    let t0 = Instant::now();
    let own = StackConfig::load(&a.run.join(STACK_FILE));
    let cfg = match &a.config {
        Some(p) => StackConfig::load(p)?,
        None => own
            .as_ref()
            .map_err(|e| anyhow::anyhow!("{e} (give --config FILE)"))?
            .clone(),
    };
    let summary: Option<RunSummary> = read_json(&a.run.join("summary.json")).ok();
    let scenario = match (a.scenario, &summary) {
        (Some(s), _) => s,
        (None, Some(s)) => s.scenario.parse().context("the run's scenario")?,
        (None, None) => anyhow::bail!(
            "{} has no summary.json naming the scenario: give --scenario",
            a.run.display()
        ),
    };
    let recorded_law = summary
        .as_ref()
        .and_then(|s| s.controller.parse::<LawKind>().ok());
    let law = a.controller.or(recorded_law).unwrap_or_default();
    let what_if = a.config.is_some() || recorded_law.is_some_and(|l| l != law);
    let model = cfg.core.model()?;
    let sc = Scenario::new(scenario, &model);
    let keep_rows = what_if || a.out.is_some();
    let replayer = || -> anyhow::Result<Replayer> {
        let (obs, mut ctl) = trms_core::sim::build_loop(&cfg.core, &sc, law)?;
        // The planner's iterations on a second core, as the stack's controller runs them
        // (the same commands either way): replay is then bound by the loop's own work.
        if cfg.stack.plan_solve == PlanSolve::Worker {
            ctl.solve_plan_on_worker()
                .context("starting the planner's worker thread")?;
        }
        Ok(Replayer::new(
            obs,
            ctl,
            cfg.core.loop_.dt(),
            what_if,
            keep_rows,
        ))
    };
    let (out, counts, held_frames_peak) = match replay::stream(&a.run, replayer()?)? {
        Streamed::Done(r) => (r.outcome, r.counts, Some(r.held_peak)),
        Streamed::Unsorted => {
            let log = replay::load(&a.run)?;
            (replay::replay(&log, replayer()?), log.counts, None)
        }
    };
    let dt = cfg.core.loop_.dt();
    let replay_s = t0.elapsed().as_secs_f64();
    let rep = Report {
        ticks: out.ticks,
        compared: out.commands_compared,
        estimates_compared: out.estimates_compared,
        identical: !what_if && out.first_divergence.is_none() && out.commands_compared > 0,
        first_divergence: out.first_divergence.clone(),
        what_if,
        scenario: scenario.name().into(),
        controller: law.name().into(),
        segments: counts.segments,
        streamed: held_frames_peak.is_some(),
        held_frames_peak,
        damaged_frames: counts.read.corrupt,
        truncated_tail_bytes: counts.read.truncated_tail_bytes,
        foreign_commands: counts.foreign_commands,
        unreplayable: out.unreplayable,
        replay_s,
        speed_x: out.ticks as f64 * dt / replay_s.max(1e-9),
    };
    if what_if || a.out.is_some() {
        let dir = a.out.clone().unwrap_or_else(|| a.run.join("replay"));
        write_what_if(
            &dir,
            &out.rows,
            &format!("{} / {}", scenario.name(), law.name()),
        )?;
    }
    if a.json {
        println!("{}", serde_json::to_string_pretty(&rep)?);
    } else {
        print_human(&rep);
    }
    Ok(())
}

fn write_what_if(
    dir: &std::path::Path,
    rows: &[replay::ReplayRow],
    title: &str,
) -> anyhow::Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    let mut w = csv::Writer::from_path(dir.join("replay.csv"))?;
    for r in rows {
        w.serialize(r)?;
    }
    w.flush()?;
    crate::plot::replay(&dir.join("replay.png"), title, rows)
}

fn print_human(r: &Report) {
    println!(
        "{} / {}{}: {} ticks in {} segment(s), {} commands compared ({:.0}x real time)",
        r.scenario,
        r.controller,
        if r.what_if { " (what-if)" } else { "" },
        r.ticks,
        r.segments,
        r.compared,
        r.speed_x
    );
    match (&r.first_divergence, r.what_if) {
        (None, false) if r.identical => {
            println!("  identical: every recomputed command is the recorded one, bit for bit")
        }
        (None, _) => println!("  nothing to compare"),
        (Some(d), _) => println!(
            "  first {} at tick {}: {} {} recorded {:?}, replayed {:?} ({})",
            if r.what_if {
                "difference"
            } else {
                "divergence"
            },
            d.tick,
            d.stage,
            d.field,
            d.recorded,
            d.replayed,
            d.why
        ),
    }
    if r.damaged_frames + r.truncated_tail_bytes + r.foreign_commands + r.unreplayable > 0 {
        println!(
            "  log: {} damaged frames, {} bytes of truncated tail, {} commands from other publishers, {} estimates without their measurement",
            r.damaged_frames, r.truncated_tail_bytes, r.foreign_commands, r.unreplayable
        );
    }
}
