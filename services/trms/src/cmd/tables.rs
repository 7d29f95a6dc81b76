//! `trms tables`: the paper's Tables 1 and 2 beside this project's figures.
//!
//! The PID, C-RGA, M-RGA and ASOSM columns are the paper's (from other papers, other rigs);
//! "optimal" is the open-loop optimal-control bound of the default model recorded in the
//! specification (both axes weighted equally): what any controller can reach on this rig.

use super::load_config;
use super::sim::simulate;
use clap::Args;
use serde::Serialize;
use std::path::PathBuf;
use trms_core::control::LawKind;
use trms_core::scenario::ScenarioName;

#[derive(Args)]
pub struct TablesArgs {
    #[arg(long)]
    config: Option<PathBuf>,
    /// Print JSON on stdout.
    #[arg(long)]
    json: bool,
    /// Ideal measurement (true rates, no quantization) instead of the encoder model.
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

#[derive(Serialize)]
struct Row {
    reference: &'static str,
    axis: &'static str,
    controller: &'static str,
    error_index: f64,
    control_index: f64,
    chattering: f64,
}

#[derive(Serialize)]
struct Tables {
    ideal_measurement: bool,
    rows: Vec<Row>,
}

pub fn run(a: TablesArgs) -> anyhow::Result<()> {
    let mut cfg = load_config(a.config.as_deref())?;
    if a.ideal {
        cfg.sensor.ideal = true;
    }
    let mut rows = Vec::new();
    for (sc, name) in [
        (ScenarioName::Square, "square"),
        (ScenarioName::Sine, "sine"),
    ] {
        for law in LawKind::ALL {
            let (s, _) = simulate(&cfg, sc, law, None, false)?;
            for (axis, e, c, ch) in [
                (
                    "h",
                    s.indices.error_index.h,
                    s.indices.control_index.h,
                    s.indices.chattering.h,
                ),
                (
                    "v",
                    s.indices.error_index.v,
                    s.indices.control_index.v,
                    s.indices.chattering.v,
                ),
            ] {
                rows.push(Row {
                    reference: name,
                    axis,
                    controller: law.name(),
                    error_index: e,
                    control_index: c,
                    chattering: ch,
                });
            }
        }
    }
    if a.json {
        println!(
            "{}",
            serde_json::to_string_pretty(&Tables {
                ideal_measurement: a.ideal,
                rows
            })?
        );
        return Ok(());
    }
    let ours = |r: &str, ax: &str, law: LawKind, f: fn(&Row) -> f64| {
        rows.iter()
            .find(|x| x.reference == r && x.axis == ax && x.controller == law.name())
            .map(f)
            .unwrap_or(f64::NAN)
    };
    let measurement = if a.ideal {
        "ideal measurement"
    } else {
        "4096-count encoders, Levant rates"
    };
    println!("Table 1: error index (sum of |e| at t = 0, 0.05, ..., 50 s); this project: {measurement}, 1 kHz, one-sample delay");
    let optimal: Vec<Option<f64>> = OPTIMAL_ERROR.iter().map(|o| Some(o.2)).collect();
    print_table(&PAPER_ERROR, &optimal, |r, ax, law| {
        ours(r, ax, law, |x| x.error_index)
    });
    println!();
    println!("Table 2: control index (sum of |u| in normalised duty at the same instants)");
    print_table(&PAPER_CONTROL, &[None; 4], |r, ax, law| {
        ours(r, ax, law, |x| x.control_index)
    });
    println!();
    println!("Chattering (total variation of u per second):");
    for r in ["square", "sine"] {
        for ax in ["h", "v"] {
            println!(
                "  {r:<7}{ax:<3} smdo-smc {:>8.3}   pid {:>8.3}   smc {:>9.3}",
                ours(r, ax, LawKind::SmdoSmc, |x| x.chattering),
                ours(r, ax, LawKind::Pid, |x| x.chattering),
                ours(r, ax, LawKind::Smc, |x| x.chattering),
            );
        }
    }
    println!("* the paper's figures (other rigs, other parameter sets).");
    Ok(())
}

/// One table: the paper's five columns, this project's three laws, and optionally the
/// optimal-control bound.
fn print_table(
    paper: &[(&str, &str, [f64; 5]); 4],
    optimal: &[Option<f64>],
    ours: impl Fn(&str, &str, LawKind) -> f64,
) {
    let opt_head = if optimal.iter().any(Option::is_some) {
        " |  optimal"
    } else {
        ""
    };
    println!(
        "{:<7}{:<5}{:>9}{:>9}{:>9}{:>9}{:>10} | {:>9}{:>9}{:>9}{opt_head}",
        "ref", "axis", "PID*", "C-RGA*", "M-RGA*", "ASOSM*", "SMDO-SMC*", "smdo-smc", "pid", "smc"
    );
    for ((r, ax, p), opt) in paper.iter().zip(optimal) {
        let opt = opt.map(|o| format!(" | {o:>8.1}")).unwrap_or_default();
        println!(
            "{r:<7}{ax:<5}{:>9.2}{:>9.2}{:>9.2}{:>9.2}{:>10.2} | {:>9.2}{:>9.2}{:>9.2}{opt}",
            p[0],
            p[1],
            p[2],
            p[3],
            p[4],
            ours(r, ax, LawKind::SmdoSmc),
            ours(r, ax, LawKind::Pid),
            ours(r, ax, LawKind::Smc),
        );
    }
}
