//! `trms tables`: the paper's Tables 1 and 2 beside this project's figures, and the cases the
//! tuner never saw.
//!
//! The PID, C-RGA, M-RGA and ASOSM columns are the paper's (from other papers, other rigs);
//! "optimal" is the open-loop optimal-control bound of the default model recorded in the
//! specification (both axes weighted equally). `smdo-smc` is this project's law (the plan
//! through the rotor lag fed forward, the model-based observer); `smdo-smc-paper` the paper's
//! law on the prefiltered reference with Levant rates. Held out from tuning: a random
//! sequence of steps, the sine at 0.04 Hz, and the square wave with sensor noise of a seed the
//! tuner never used. Runs are spread over the cores.

use super::sim::simulate;
use super::{load_config, par_map};
use clap::Args;
use serde::Serialize;
use std::path::PathBuf;
use trms_contract::stack::PlanSolve;
use trms_core::config::Config;
use trms_core::control::LawKind;
use trms_core::scenario::ScenarioName;

#[derive(Args)]
pub struct TablesArgs {
    #[arg(long)]
    config: Option<PathBuf>,
    /// Print JSON on stdout.
    #[arg(long)]
    json: bool,
    /// Ideal measurement (true angles and rates) instead of the encoder model.
    #[arg(long)]
    ideal: bool,
}

/// (reference, axis, [PID, C-RGA, M-RGA, ASOSM, SMDO-SMC]) from the paper.
const PAPER_ERROR: [(&str, &str, [f64; 5]); 4] = [
    ("square", "h", [150.22, 141.52, 134.03, 83.70, 80.6]),
    ("square", "v", [112.85, 96.36, 90.21, 45.80, 30.76]),
    ("sine", "h", [23.21, 19.33, 20.92, 32.33, 2.88]),
    ("sine", "v", [65.74, 51.78, 52.61, 43.20, 23.01]),
];
const PAPER_CONTROL: [(&str, &str, [f64; 5]); 4] = [
    ("square", "h", [202.0, 171.28, 165.32, 42.34, 57.48]),
    ("square", "v", [656.37, 591.65, 551.59, 487.29, 299.8]),
    ("sine", "h", [27.41, 20.12, 18.93, 10.68, 23.97]),
    ("sine", "v", [611.70, 500.2, 501.78, 515.42, 318.7]),
];
/// Open-loop optimal control of the default model, both axes weighted equally (spec section 4).
const OPTIMAL_ERROR: [(&str, &str, f64); 4] = [
    ("square", "h", 64.1),
    ("square", "v", 63.3),
    ("sine", "h", 3.8),
    ("sine", "v", 28.9),
];

/// Sensor noise and seed of the held-out noisy case (the tuner's replicas use seeds 1000+).
const HELD_OUT_NOISE_RAD: f64 = 5e-4;
const HELD_OUT_NOISE_SEED: u64 = 4242;

/// The controllers of the tables: this project's law, the paper's, and the two baselines.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Column {
    Law(LawKind),
    PaperLaw,
}

impl Column {
    const ALL: [Column; 4] = [
        Column::Law(LawKind::SmdoSmc),
        Column::PaperLaw,
        Column::Law(LawKind::Pid),
        Column::Law(LawKind::Smc),
    ];
    fn name(&self) -> &'static str {
        match self {
            Column::Law(l) => l.name(),
            Column::PaperLaw => "smdo-smc-paper",
        }
    }
    fn setup(&self, cfg: &Config) -> (Config, LawKind) {
        match self {
            Column::Law(l) => (*cfg, *l),
            Column::PaperLaw => (cfg.with_paper_law(), LawKind::SmdoSmc),
        }
    }
}

/// One case: a named reference, its scenario and what it changes in the sensor.
#[derive(Debug, Clone, Copy)]
struct Case {
    reference: &'static str,
    scenario: ScenarioName,
    noise: Option<(f64, u64)>,
    held_out: bool,
}

const CASES: [Case; 5] = [
    Case {
        reference: "square",
        scenario: ScenarioName::Square,
        noise: None,
        held_out: false,
    },
    Case {
        reference: "sine",
        scenario: ScenarioName::Sine,
        noise: None,
        held_out: false,
    },
    Case {
        reference: "steps",
        scenario: ScenarioName::Steps,
        noise: None,
        held_out: true,
    },
    Case {
        reference: "sine-fast",
        scenario: ScenarioName::SineFast,
        noise: None,
        held_out: true,
    },
    Case {
        reference: "square-noise",
        scenario: ScenarioName::Square,
        noise: Some((HELD_OUT_NOISE_RAD, HELD_OUT_NOISE_SEED)),
        held_out: true,
    },
];

#[derive(Serialize)]
struct Row {
    reference: &'static str,
    held_out: bool,
    axis: &'static str,
    controller: &'static str,
    error_index: f64,
    control_index: f64,
    /// Duty total variation per second.
    chattering: f64,
    /// RMS of the duty above 5 Hz.
    duty_rms_above_5hz: f64,
}

#[derive(Serialize)]
struct FaultRow {
    scenario: &'static str,
    controller: &'static str,
    /// Seconds after the fault from which both angles stayed within 0.05 rad (null: never).
    recovered_after_s: Option<f64>,
    worst_pitch_error_rad: f64,
}

#[derive(Serialize)]
struct Tables {
    ideal_measurement: bool,
    rows: Vec<Row>,
    faults: Vec<FaultRow>,
}

pub fn run(a: TablesArgs) -> anyhow::Result<()> {
    let mut cfg = load_config(a.config.as_deref())?;
    if a.ideal {
        cfg.sensor.ideal = true;
    }
    let jobs: Vec<(Case, Column)> = CASES
        .iter()
        .flat_map(|c| Column::ALL.map(|l| (*c, l)))
        .collect();
    let results = par_map(&jobs, |(case, col)| {
        let (mut c, law) = col.setup(&cfg);
        if let Some((std, seed)) = case.noise {
            c.sensor.noise_std_rad = std;
            c.sensor.seed = seed;
        }
        simulate(&c, case.scenario, law, None, false, PlanSolve::Inline).map(|r| r.0)
    });
    let fault_jobs: Vec<Column> = Column::ALL.to_vec();
    let fault_results = par_map(&fault_jobs, |col| {
        let (c, law) = col.setup(&cfg);
        simulate(
            &c,
            ScenarioName::StabilizeLoe,
            law,
            None,
            false,
            PlanSolve::Inline,
        )
        .map(|r| r.0)
    });
    let mut rows = Vec::new();
    for ((case, col), s) in jobs.iter().zip(results) {
        let s = s?;
        let i = &s.indices;
        for (axis, e, c, ch, hf) in [
            (
                "h",
                i.error_index.h,
                i.control_index.h,
                i.chattering.h,
                i.duty_rms_above_5hz.h,
            ),
            (
                "v",
                i.error_index.v,
                i.control_index.v,
                i.chattering.v,
                i.duty_rms_above_5hz.v,
            ),
        ] {
            rows.push(Row {
                reference: case.reference,
                held_out: case.held_out,
                axis,
                controller: col.name(),
                error_index: e,
                control_index: c,
                chattering: ch,
                duty_rms_above_5hz: hf,
            });
        }
    }
    let mut faults = Vec::new();
    for (col, s) in fault_jobs.iter().zip(fault_results) {
        let s = s?;
        let r = s.recovery.expect("stabilize-loe schedules a fault");
        faults.push(FaultRow {
            scenario: "stabilize-loe",
            controller: col.name(),
            recovered_after_s: r.recovered_after_s,
            worst_pitch_error_rad: r.worst_error.v,
        });
    }
    if a.json {
        println!(
            "{}",
            serde_json::to_string_pretty(&Tables {
                ideal_measurement: a.ideal,
                rows,
                faults,
            })?
        );
        return Ok(());
    }
    print_human(&rows, &faults, a.ideal);
    Ok(())
}

fn print_human(rows: &[Row], faults: &[FaultRow], ideal: bool) {
    let ours = |r: &str, ax: &str, c: Column, f: fn(&Row) -> f64| {
        rows.iter()
            .find(|x| x.reference == r && x.axis == ax && x.controller == c.name())
            .map(f)
            .unwrap_or(f64::NAN)
    };
    let measurement = if ideal {
        "ideal measurement"
    } else {
        "4096-count encoders"
    };
    println!("Table 1: error index (sum of |e| at t = 0, 0.05, ..., 50 s); this project: {measurement}, 1 kHz, one-sample delay");
    let optimal: Vec<Option<f64>> = OPTIMAL_ERROR.iter().map(|o| Some(o.2)).collect();
    print_table(&PAPER_ERROR, &optimal, |r, ax, c| {
        ours(r, ax, c, |x| x.error_index)
    });
    for r in ["square", "sine"] {
        let sum =
            |c: Column| ours(r, "h", c, |x| x.error_index) + ours(r, "v", c, |x| x.error_index);
        println!(
            "  {r:<7}H+V: smdo-smc {:.1}, smdo-smc-paper {:.1}, pid {:.1}, smc {:.1}",
            sum(Column::ALL[0]),
            sum(Column::ALL[1]),
            sum(Column::ALL[2]),
            sum(Column::ALL[3]),
        );
    }
    println!();
    println!("Table 2: control index (sum of |u| in normalised duty at the same instants)");
    print_table(&PAPER_CONTROL, &[None; 4], |r, ax, c| {
        ours(r, ax, c, |x| x.control_index)
    });
    println!();
    println!("Held out from tuning (error index):");
    println!(
        "{:<14}{:<5}{:>10}{:>16}{:>9}{:>9}",
        "ref", "axis", "smdo-smc", "smdo-smc-paper", "pid", "smc"
    );
    for r in ["steps", "sine-fast", "square-noise"] {
        for ax in ["h", "v"] {
            let v: Vec<f64> = Column::ALL
                .iter()
                .map(|c| ours(r, ax, *c, |x| x.error_index))
                .collect();
            println!(
                "{r:<14}{ax:<5}{:>10.2}{:>16.2}{:>9.2}{:>9.2}",
                v[0], v[1], v[2], v[3]
            );
        }
    }
    println!();
    println!("Chattering: duty total variation per second / duty RMS above 5 Hz:");
    for r in ["square", "sine"] {
        for ax in ["h", "v"] {
            let cell = |c: Column| {
                format!(
                    "{:>6.3} / {:.4}",
                    ours(r, ax, c, |x| x.chattering),
                    ours(r, ax, c, |x| x.duty_rms_above_5hz)
                )
            };
            println!(
                "  {r:<7}{ax:<3} smdo-smc {}   smdo-smc-paper {}   pid {}   smc {}",
                cell(Column::ALL[0]),
                cell(Column::ALL[1]),
                cell(Column::ALL[2]),
                cell(Column::ALL[3]),
            );
        }
    }
    println!();
    println!("stabilize-loe (20 % main-thrust loss at 20 s): back within 0.05 rad for good after");
    for f in faults {
        match f.recovered_after_s {
            Some(s) => println!(
                "  {:<15} {s:>6.2} s (worst pitch error {:.3} rad)",
                f.controller, f.worst_pitch_error_rad
            ),
            None => println!("  {:<15} not recovered", f.controller),
        }
    }
    println!("* the paper's figures (other rigs, other parameter sets).");
}

/// One table: the paper's five columns, this project's four, and optionally the
/// optimal-control bound.
fn print_table(
    paper: &[(&str, &str, [f64; 5]); 4],
    optimal: &[Option<f64>],
    ours: impl Fn(&str, &str, Column) -> f64,
) {
    let opt_head = if optimal.iter().any(Option::is_some) {
        " |  optimal"
    } else {
        ""
    };
    println!(
        "{:<7}{:<5}{:>9}{:>9}{:>9}{:>9}{:>10} | {:>9}{:>9}{:>9}{:>9}{opt_head}",
        "ref",
        "axis",
        "PID*",
        "C-RGA*",
        "M-RGA*",
        "ASOSM*",
        "SMDO-SMC*",
        "smdo-smc",
        "paper",
        "pid",
        "smc"
    );
    for ((r, ax, p), opt) in paper.iter().zip(optimal) {
        let opt = opt.map(|o| format!(" | {o:>8.1}")).unwrap_or_default();
        println!(
            "{r:<7}{ax:<5}{:>9.2}{:>9.2}{:>9.2}{:>9.2}{:>10.2} | {:>9.2}{:>9.2}{:>9.2}{:>9.2}{opt}",
            p[0],
            p[1],
            p[2],
            p[3],
            p[4],
            ours(r, ax, Column::ALL[0]),
            ours(r, ax, Column::ALL[1]),
            ours(r, ax, Column::ALL[2]),
            ours(r, ax, Column::ALL[3]),
        );
    }
}
