//! `trms tune`: coordinate search over a controller's gains on this rig's model.
//!
//! How a lab re-tunes for its own parameter set. The objective is scored on the training
//! cases only (`ScenarioName::TRAINING`: other amplitudes, periods, steps and fault time than
//! any reported scenario, so the tuner never scores the figures it is judged by): the weighted
//! error indices, plus `chatter_weight` times the duty total variation, plus
//! `recovery_weight` times the fault case's recovery time, evaluated with
//! the configured sensor model in the loop (tuning with ideal measurement gives gains that
//! limit-cycle once angles are quantized). A diverged run scores 1e9. The search multiplies
//! and divides each gain by a factor, keeps what improves the objective, and halves the
//! factor's logarithm when a full sweep finds nothing; then a seeded (1+1) evolution strategy
//! perturbs all gains at once to leave the valleys where coordinate search stalls.

use super::sim::simulate;
use super::{load_config, par_map};
use anyhow::bail;
use clap::Args;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use std::path::PathBuf;
use trms_contract::stack::PlanSolve;
use trms_core::config::Config;
use trms_core::control::LawKind;
use trms_core::scenario::ScenarioName;

#[derive(Args)]
pub struct TuneArgs {
    /// Control law to tune.
    #[arg(long, value_enum, default_value_t)]
    controller: LawKind,
    /// Starting configuration (TOML); its other sections are kept.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Most objective evaluations (each runs two 50 s scenarios).
    #[arg(long, default_value_t = 300, value_parser = clap::value_parser!(u64).range(1..))]
    max_evals: u64,
    /// Weight of the chattering index in the objective.
    #[arg(long, default_value_t = 2.0)]
    chatter_weight: f64,
    /// Weights of the yaw and pitch error indices in the objective.
    #[arg(long, value_delimiter = ',', default_values_t = [1.0, 1.0])]
    weights: Vec<f64>,
    /// Weight of the fault case's recovery time (s) in the objective.
    #[arg(long, default_value_t = 10.0)]
    recovery_weight: f64,
    /// Also score each candidate with this many replicas whose sensors add 1e-4 rad of noise
    /// (other seeds), and average: favours gains that are good, not lucky.
    #[arg(long, default_value_t = 0)]
    robust: u32,
    /// Also tune the reference prefilter (shared by all laws: tune it with the main law first).
    #[arg(long)]
    prefilter: bool,
    /// Seed of the evolution strategy's generator.
    #[arg(long, default_value_t = 7)]
    seed: u64,
    /// Write the tuned configuration (whole file) here.
    #[arg(long)]
    write: Option<PathBuf>,
}

type Knob = (&'static str, fn(&mut Config) -> &mut f64);

/// The reference prefilter is shared by every law, so it is tuned only on request.
const PREFILTER: [Knob; 2] = [
    ("reference.prefilter_omega_rad_s.h", |c| {
        &mut c.reference.prefilter_omega_rad_s.h
    }),
    ("reference.prefilter_omega_rad_s.v", |c| {
        &mut c.reference.prefilter_omega_rad_s.v
    }),
];

fn knobs(law: LawKind, prefilter: bool) -> Vec<Knob> {
    let mut k = law_knobs(law);
    if prefilter {
        k.extend(PREFILTER);
    }
    k
}

fn law_knobs(law: LawKind) -> Vec<Knob> {
    match law {
        LawKind::SmdoSmc => vec![
            ("smdo_smc.lambda.h", |c| &mut c.smdo_smc.lambda.h),
            ("smdo_smc.lambda.v", |c| &mut c.smdo_smc.lambda.v),
            ("smdo_smc.k2.h", |c| &mut c.smdo_smc.k2.h),
            ("smdo_smc.k2.v", |c| &mut c.smdo_smc.k2.v),
            ("smdo_smc.k3.h", |c| &mut c.smdo_smc.k3.h),
            ("smdo_smc.k3.v", |c| &mut c.smdo_smc.k3.v),
            ("smdo_smc.delta1_lipschitz.h", |c| {
                &mut c.smdo_smc.delta1_lipschitz.h
            }),
            ("smdo_smc.delta1_lipschitz.v", |c| {
                &mut c.smdo_smc.delta1_lipschitz.v
            }),
            ("smdo_smc.cross_weight", |c| &mut c.smdo_smc.cross_weight),
            ("observer.smdo_k1.h", |c| &mut c.observer.smdo_k1.h),
            ("observer.smdo_k1.v", |c| &mut c.observer.smdo_k1.v),
            ("observer.smdo_gamma_s.h", |c| {
                &mut c.observer.smdo_gamma_s.h
            }),
            ("observer.smdo_gamma_s.v", |c| {
                &mut c.observer.smdo_gamma_s.v
            }),
            ("observer.rate_lipschitz.h", |c| {
                &mut c.observer.rate_lipschitz.h
            }),
            ("observer.rate_lipschitz.v", |c| {
                &mut c.observer.rate_lipschitz.v
            }),
            ("actuator.j1_min", |c| &mut c.actuator.j1_min),
            ("actuator.max_duty_below_rotor.v", |c| {
                &mut c.actuator.max_duty_below_rotor.v
            }),
        ],
        LawKind::Pid => vec![
            ("pid.kp.h", |c| &mut c.pid.kp.h),
            ("pid.kp.v", |c| &mut c.pid.kp.v),
            ("pid.ki.h", |c| &mut c.pid.ki.h),
            ("pid.ki.v", |c| &mut c.pid.ki.v),
            ("pid.kd.h", |c| &mut c.pid.kd.h),
            ("pid.kd.v", |c| &mut c.pid.kd.v),
            ("pid.derivative_filter_rad_s.h", |c| {
                &mut c.pid.derivative_filter_rad_s.h
            }),
            ("pid.derivative_filter_rad_s.v", |c| {
                &mut c.pid.derivative_filter_rad_s.v
            }),
        ],
        LawKind::Smc => vec![
            ("smc.lambda.h", |c| &mut c.smc.lambda.h),
            ("smc.lambda.v", |c| &mut c.smc.lambda.v),
            ("smc.k.h", |c| &mut c.smc.k.h),
            ("smc.k.v", |c| &mut c.smc.k.v),
            ("smc.k3.h", |c| &mut c.smc.k3.h),
            ("smc.k3.v", |c| &mut c.smc.k3.v),
        ],
    }
}

/// Objective and its parts, or None for an invalid configuration.
fn evaluate(cfg: &Config, law: LawKind, a: &TuneArgs) -> Option<(f64, [f64; 4])> {
    if cfg.validate().is_err() {
        return None;
    }
    let replicas: Vec<Config> = std::iter::once(*cfg)
        .chain((0..a.robust).map(|i| {
            let mut c = *cfg;
            c.sensor.noise_std_rad = 1e-4;
            c.sensor.seed = 1000 + u64::from(i);
            c
        }))
        .collect();
    let (mut obj, mut parts) = (0.0, [0.0; 4]);
    for c in &replicas {
        let (o, p) = evaluate_one(c, law, a)?;
        obj += o / replicas.len() as f64;
        for (acc, x) in parts.iter_mut().zip(p) {
            *acc += x / replicas.len() as f64;
        }
    }
    Some((obj, parts))
}

fn evaluate_one(cfg: &Config, law: LawKind, a: &TuneArgs) -> Option<(f64, [f64; 4])> {
    // The training cases only: never a scenario any table or test reports.
    let runs = par_map(&ScenarioName::TRAINING, |sc| {
        simulate(cfg, *sc, law, None, false, PlanSolve::Inline)
            .ok()
            .map(|r| r.0)
    });
    let mut obj = 0.0;
    let mut parts = [0.0; 4];
    for (k, r) in runs.into_iter().enumerate() {
        let r = r?;
        if r.diverged || r.max_abs_angle.v > 1.2 {
            return Some((1e9, [f64::NAN; 4]));
        }
        let i = &r.indices;
        parts[k] = i.error_index.h + i.error_index.v;
        obj += a.weights[0] * i.error_index.h
            + a.weights[1] * i.error_index.v
            + a.chatter_weight * (i.chattering.h + i.chattering.v);
        if let Some(rec) = r.recovery {
            // Seconds until back within the band for good; the rest of the run if never.
            obj += a.recovery_weight * rec.recovered_after_s.unwrap_or(35.0);
        }
    }
    Some((if obj.is_finite() { obj } else { 1e9 }, parts))
}

/// Rounds to three significant digits, so the tuned values are the ones a config file shows.
fn round3(x: f64) -> f64 {
    if x == 0.0 || !x.is_finite() {
        return x;
    }
    let scale = 10f64.powi(2 - x.abs().log10().floor() as i32);
    (x * scale).round() / scale
}

pub fn run(a: TuneArgs) -> anyhow::Result<()> {
    let law = a.controller;
    if a.weights.len() != 2 || a.weights.iter().any(|w| !(w.is_finite() && *w >= 0.0)) {
        bail!("--weights needs 2 non-negative numbers (yaw, pitch)");
    }
    let mut cfg = load_config(a.config.as_deref())?;
    let knobs = knobs(law, a.prefilter);
    let Some((mut best, mut parts)) = evaluate(&cfg, law, &a) else {
        bail!("the starting configuration does not run");
    };
    eprintln!(
        "start: objective {best:.2}  (H+V train-square {:.1}, train-sine {:.1}, train-steps {:.1}, train-loe {:.1})",
        parts[0], parts[1], parts[2], parts[3]
    );
    let mut evals = 1;
    let bar = indicatif::ProgressBar::new(a.max_evals);
    let report = |evals: u64, what: &str, obj: f64, p: &[f64; 4]| {
        bar.set_position(evals);
        bar.println(format!(
            "{evals:>4}: {what}: objective {obj:.2} (H+V {:.1} {:.1} {:.1} {:.1})",
            p[0], p[1], p[2], p[3]
        ));
    };
    // Phase 1: coordinate search (one gain at a time, multiplicative steps).
    let mut factor: f64 = 2.0;
    while evals < a.max_evals / 2 && factor > 1.04 {
        let mut improved = false;
        for (name, get) in &knobs {
            for f in [factor, 1.0 / factor] {
                if evals >= a.max_evals / 2 {
                    break;
                }
                let mut trial = cfg;
                *get(&mut trial) = round3(*get(&mut trial) * f);
                evals += 1;
                if let Some((obj, p)) = evaluate(&trial, law, &a) {
                    if obj < best - 1e-9 {
                        report(evals, &format!("{name} x{f:.3}"), obj, &p);
                        (best, parts, cfg, improved) = (obj, p, trial, true);
                        break;
                    }
                }
            }
        }
        if !improved {
            factor = factor.sqrt();
        }
    }
    // Phase 2: (1+1) evolution strategy on all gains at once (log-normal steps, the 1/5 success
    // rule for the step size), which escapes the valleys coordinate search stalls in. Seeded,
    // so a tuning run is reproducible.
    let mut rng = ChaCha8Rng::seed_from_u64(a.seed);
    let mut sigma: f64 = 0.3;
    while evals < a.max_evals {
        if sigma < 0.02 {
            sigma = 0.3; // restart the step size: another look around the current best
        }
        let mut trial = cfg;
        for (_, get) in &knobs {
            let z: f64 = StandardNormal.sample(&mut rng);
            *get(&mut trial) = round3(*get(&mut trial) * (sigma * z).exp());
        }
        evals += 1;
        match evaluate(&trial, law, &a) {
            Some((obj, p)) if obj < best - 1e-9 => {
                report(evals, &format!("all gains, step {sigma:.3}"), obj, &p);
                (best, parts, cfg) = (obj, p, trial);
                sigma *= 1.5;
            }
            _ => sigma *= 1.5f64.powf(-0.25),
        }
        bar.set_position(evals);
    }
    bar.finish_and_clear();
    println!(
        "# tuned {} in {evals} evaluations: objective {best:.2}",
        law.name()
    );
    println!(
        "# H+V error indices: train-square {:.2}, train-sine {:.2}, train-steps {:.2}, train-loe {:.2}",
        parts[0], parts[1], parts[2], parts[3]
    );
    for (name, get) in &knobs {
        println!("{name} = {}", *get(&mut cfg));
    }
    if let Some(p) = &a.write {
        std::fs::write(p, cfg.to_toml_string())?;
        println!("# wrote {}", p.display());
    }
    Ok(())
}
