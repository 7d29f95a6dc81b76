//! `trms sim`: the closed loop in-process, or an open-loop replay of recorded inputs.

use super::load_config;
use crate::plot;
use crate::report::SimSummary;
use anyhow::{bail, Context};
use clap::Args;
use std::path::{Path, PathBuf};
use std::time::Instant;
use trms_contract::stack::PlanSolve;
use trms_core::config::Config;
use trms_core::control::LawKind;
use trms_core::model::RateState;
use trms_core::scenario::{Scenario, ScenarioName};
use trms_core::sim::{build_loop, run_built_loop, run_open_loop, TrajectoryRow};
use trms_core::Axes;

#[derive(Args)]
pub struct SimArgs {
    /// Scenario (spec section 3, plus the held-out and training cases).
    #[arg(long, value_enum, required_unless_present = "open_loop")]
    scenario: Option<ScenarioName>,
    /// Control law.
    #[arg(long, value_enum, default_value_t)]
    controller: LawKind,
    /// Configuration file (TOML); defaults are built in (`trms config` prints them).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Simulated time, s (default: the scenario's, 50 s).
    #[arg(long, allow_negative_numbers = true)]
    duration: Option<f64>,
    /// Closed loop: directory for trajectory.csv, summary.json, angles.png, controls.png.
    /// Open loop: the output CSV file.
    #[arg(long)]
    out: Option<PathBuf>,
    /// Print the summary as JSON on stdout.
    #[arg(long)]
    json: bool,
    /// Ideal measurement: the observer gets the true rates instead of differentiating
    /// quantized angles (for comparison).
    #[arg(long)]
    ideal: bool,
    /// Open loop: CSV with columns t,U_h,U_v (each input held until the next t).
    #[arg(long, conflicts_with = "scenario")]
    open_loop: Option<PathBuf>,
    /// Open loop: initial state a_h,a_v,Omega_h,Omega_v,u_hh,u_vv (default: all zero).
    #[arg(long, requires = "open_loop", allow_hyphen_values = true)]
    x0: Option<String>,
}

pub fn run(a: SimArgs) -> anyhow::Result<()> {
    let mut cfg = load_config(a.config.as_deref())?;
    if let Some(inputs) = &a.open_loop {
        let Some(out) = &a.out else {
            bail!("--open-loop needs --out OUT.csv")
        };
        return open_loop(&cfg, inputs, out, a.x0.as_deref());
    }
    if a.ideal {
        cfg.sensor.ideal = true;
    }
    let Some(name) = a.scenario else {
        bail!("--scenario is needed without --open-loop")
    };
    let law = a.controller;
    let (summary, rows) = simulate(
        &cfg,
        name,
        law,
        a.duration,
        a.out.is_some(),
        PlanSolve::Worker,
    )?;
    if let Some(dir) = &a.out {
        write_run_dir(dir, &summary, &rows)?;
    }
    if a.json {
        println!("{}", serde_json::to_string_pretty(&summary)?);
    } else {
        summary.print_human();
        if let Some(dir) = &a.out {
            println!(
                "  wrote {}/{{trajectory.csv, summary.json, angles.png, controls.png}}",
                dir.display()
            );
        }
    }
    Ok(())
}

/// Runs one scenario; keeps the rows only when asked (a table run does not need them). `plan`:
/// where the planner's iterations run; on a worker thread the run takes a second core and is
/// bit for bit the same, so only a run that has the machine to itself should ask for it (batch
/// runs already keep every core busy with simulations).
pub fn simulate(
    cfg: &Config,
    name: ScenarioName,
    law: LawKind,
    duration: Option<f64>,
    keep_rows: bool,
    plan: PlanSolve,
) -> anyhow::Result<(SimSummary, Vec<TrajectoryRow>)> {
    let model = cfg.model()?;
    let scenario = Scenario::new(name, &model);
    let duration_s = duration.unwrap_or(scenario.duration_s);
    let ticks = (duration_s * cfg.loop_.rate_hz) as u64 + 1;
    let mut rows = Vec::with_capacity(if keep_rows { ticks as usize } else { 0 });
    // A progress bar only for runs long enough to need one (and only on a terminal).
    let bar = (ticks > 2_000_000).then(|| indicatif::ProgressBar::new(ticks));
    let start = Instant::now();
    let mut built = build_loop(cfg, &scenario, law)?;
    if plan == PlanSolve::Worker {
        built
            .1
            .solve_plan_on_worker()
            .context("cannot start the planner's worker thread")?;
    }
    let s = run_built_loop(built, cfg, &scenario, duration_s, |r| {
        if keep_rows {
            rows.push(TrajectoryRow::from(r));
        }
        if let Some(b) = &bar {
            if r.k % 100_000 == 0 {
                b.set_position(r.k);
            }
        }
    })?;
    if let Some(b) = bar {
        b.finish_and_clear();
    }
    let wall_time_ms = start.elapsed().as_secs_f64() * 1e3;
    Ok((
        SimSummary {
            scenario: name.name().to_string(),
            controller: law.name().to_string(),
            cycles: s.cycles,
            duration_s,
            rate_hz: cfg.loop_.rate_hz,
            ideal_measurement: cfg.sensor.ideal,
            encoder_ppr: cfg.sensor.encoder_ppr,
            indices: s.indices,
            diverged: s.diverged,
            max_abs_angle: s.max_abs_angle,
            recovery: s.recovery,
            thrust_gain: s.thrust_gain,
            wall_time_ms,
        },
        rows,
    ))
}

fn write_run_dir(dir: &Path, summary: &SimSummary, rows: &[TrajectoryRow]) -> anyhow::Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    let path = dir.join("trajectory.csv");
    let mut w = csv::Writer::from_path(&path)
        .with_context(|| format!("cannot write {}", path.display()))?;
    for r in rows {
        w.serialize(r)?;
    }
    w.flush()?;
    let path = dir.join("summary.json");
    std::fs::write(&path, serde_json::to_string_pretty(summary)? + "\n")
        .with_context(|| format!("cannot write {}", path.display()))?;
    simulate_rows_to_plots(
        dir,
        &format!("{} / {}", summary.scenario, summary.controller),
        rows,
    )
}

/// Writes `angles.png` and `controls.png` of a run directory.
pub fn simulate_rows_to_plots(
    dir: &Path,
    title: &str,
    rows: &[TrajectoryRow],
) -> anyhow::Result<()> {
    plot::angles(&dir.join("angles.png"), title, rows)?;
    plot::controls(&dir.join("controls.png"), title, rows)
}

#[derive(serde::Serialize)]
struct StateRow {
    t: f64,
    a_h: f64,
    a_v: f64,
    #[serde(rename = "Omega_h")]
    omega_h: f64,
    #[serde(rename = "Omega_v")]
    omega_v: f64,
    u_hh: f64,
    u_vv: f64,
}

fn parse_x0(s: &str) -> anyhow::Result<RateState> {
    let v: Vec<f64> = s
        .split(',')
        .map(|x| {
            x.trim()
                .parse::<f64>()
                .with_context(|| format!("--x0: `{x}` is not a number"))
        })
        .collect::<Result<_, _>>()?;
    let [ah, av, wh, wv, uh, uv] = v[..] else {
        bail!(
            "--x0 needs 6 comma-separated values a_h,a_v,Omega_h,Omega_v,u_hh,u_vv, got {}",
            v.len()
        )
    };
    if v.iter().any(|x| !x.is_finite()) {
        bail!("--x0 values must be finite");
    }
    if uh.abs() > 1.0 || uv.abs() > 1.0 {
        bail!("--x0: rotor states u_hh, u_vv must be in [-1, 1]");
    }
    Ok(RateState {
        angle: Axes::new(ah, av),
        rate: Axes::new(wh, wv),
        rotor: Axes::new(uh, uv),
    })
}

fn open_loop(cfg: &Config, inputs: &Path, out: &Path, x0: Option<&str>) -> anyhow::Result<()> {
    let x0 = x0.map(parse_x0).transpose()?.unwrap_or_default();
    let file =
        std::fs::File::open(inputs).with_context(|| format!("cannot read {}", inputs.display()))?;
    let data = crate::inputs::read(std::io::BufReader::new(file))
        .with_context(|| inputs.display().to_string())?;
    let clipped = data
        .iter()
        .filter(|(_, u)| u.h.abs() > 1.0 || u.v.abs() > 1.0)
        .count();
    if clipped > 0 {
        eprintln!("trms: warning: {clipped} input rows outside [-1, 1] are clamped (the rotor polynomials are fitted there only)");
    }
    let mut w =
        csv::Writer::from_path(out).with_context(|| format!("cannot write {}", out.display()))?;
    let mut err = None;
    run_open_loop(cfg, &x0, &data, |t, x| {
        if err.is_none() {
            let row = StateRow {
                t,
                a_h: x.angle.h,
                a_v: x.angle.v,
                omega_h: x.rate.h,
                omega_v: x.rate.v,
                u_hh: x.rotor.h,
                u_vv: x.rotor.v,
            };
            err = w.serialize(row).err();
        }
    })?;
    if let Some(e) = err {
        return Err(e).with_context(|| format!("cannot write {}", out.display()));
    }
    w.flush()
        .with_context(|| format!("cannot write {}", out.display()))?;
    Ok(())
}
