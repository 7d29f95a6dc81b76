//! `trms robust`: Monte-Carlo over the truth's physical parameters with the controller's
//! model held at the nominal set (or set to each sample's truth).
//!
//! Each sample multiplies the plant's masses, lengths, rotor time constants, frictions and the
//! thrust-map scale `kbal` by independent factors uniform in `[1 - spread, 1 + spread]`
//! (seeded: the same seed gives the same samples), while `[model]` keeps the nominal values,
//! and runs the square and sine scenarios with the chosen controller and with the PID.
//! "Bounded": |pitch| <= 1.2 rad and |yaw| <= 3.0 rad throughout (the rig's stops are near
//! there; the model has none) and no NaN. "Beats PID": a lower H + V error index than the
//! PID on both scenarios, on the same sample. Runs are spread over the cores. `--model truth`
//! sets `[model]` to each sample's truth instead, for both laws (the PID's gravity
//! feed-forward uses it too) and the observer: the same truths without the mismatch, which
//! separates what the mismatch costs from what the law cannot do from the scenarios' start.
//! Each truth is also probed ([`trms_core::reach`]): can some probed duty keep it within the
//! bounds from the start, and can it rest at the references? The report's `feasible` object
//! gives the law's figures over the samples where both hold, so that a truth no probe could
//! save does not count against the law.

use super::sim::simulate;
use super::{load_config, par_map};
use crate::plot;
use anyhow::{bail, Context};
use clap::Args;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;
use std::path::PathBuf;
use trms_contract::stack::PlanSolve;
use trms_core::config::Config;
use trms_core::control::LawKind;
use trms_core::params::{Params, ParamsOverride};
use trms_core::reach::{self, Reach, ScenarioReach};
use trms_core::scenario::{Scenario, ScenarioName};
use trms_core::Axes;

#[derive(Args)]
pub struct RobustArgs {
    /// Number of parameter samples.
    #[arg(long, default_value_t = 200)]
    samples: usize,
    /// Largest relative change of each parameter (0.15 = +-15 %).
    #[arg(long, default_value_t = 0.15)]
    spread: f64,
    /// Seed of the samples.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Control law.
    #[arg(long, value_enum, default_value_t)]
    controller: LawKind,
    /// Configuration (its `[plant]` is the nominal set the controller's model keeps).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Print the summary as JSON on stdout.
    #[arg(long)]
    json: bool,
    /// Write summary.json (what --json prints), samples.csv and a histogram of the error
    /// indices here.
    #[arg(long)]
    out: Option<PathBuf>,
    /// What `[model]` (the observer's and both laws' belief) is: the nominal parameters (the
    /// mismatch run), or each sample's truth (the same truths without the mismatch).
    #[arg(long, value_enum, default_value_t)]
    model: Belief,
    /// Print the configuration of sample INDEX of this --seed, --spread and --config (its
    /// truth in `[plant]`, the --model's belief in `[model]`) and run nothing: `trms sim
    /// --config` it (with --controller pid for the PID's side) to see that sample's runs.
    #[arg(long, value_name = "INDEX")]
    sample_config: Option<usize>,
}

/// What the controller's model is set to in each sample.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Belief {
    #[default]
    Nominal,
    Truth,
}

/// The bounds of "bounded", rad.
const PITCH_BOUND: f64 = 1.2;
const YAW_BOUND: f64 = 3.0;

type Knob = (&'static str, fn(&mut Params) -> &mut f64);

/// The perturbed parameters: masses, lengths, rotor time constants, friction, thrust scale.
const KNOBS: [Knob; 19] = [
    ("m_mr", |p| &mut p.m_mr),
    ("m_m", |p| &mut p.m_m),
    ("m_tr", |p| &mut p.m_tr),
    ("m_t", |p| &mut p.m_t),
    ("m_cb", |p| &mut p.m_cb),
    ("m_b", |p| &mut p.m_b),
    ("m_ms", |p| &mut p.m_ms),
    ("m_ts", |p| &mut p.m_ts),
    ("l_m", |p| &mut p.l_m),
    ("l_t", |p| &mut p.l_t),
    ("l_b", |p| &mut p.l_b),
    ("l_cb", |p| &mut p.l_cb),
    ("r_ms", |p| &mut p.r_ms),
    ("r_ts", |p| &mut p.r_ts),
    ("t_mr", |p| &mut p.t_mr),
    ("t_tr", |p| &mut p.t_tr),
    ("f_v", |p| &mut p.f_v),
    ("f_h", |p| &mut p.f_h),
    ("kbal", |p| &mut p.kbal),
];

/// One sample's result.
#[derive(Debug, Clone, Copy)]
struct Sample {
    index: usize,
    /// Error indices: square h, v, sine h, v (the chosen law, then the PID).
    law: [f64; 4],
    pid: [f64; 4],
    bounded: bool,
    beats_pid: bool,
    /// What the truth's physics allows on both scenarios.
    physics: Physics,
    /// The truth's thrust gain beside the law's estimate of it.
    thrust_gain: GainCheck,
}

/// How well the law's thrust-gain estimate ([`trms_core::adapt`]) finds the truth's: the
/// truth's thrust acceleration per unit of the thrust polynomial over the belief's,
/// `kbal l / J` at level (`l_t / J_h(0)` in yaw, `l_m / J_v` in pitch), beside the estimate
/// at the end of each scenario.
#[derive(Debug, Clone, Copy)]
struct GainCheck {
    truth: Axes<f64>,
    /// At the end of the square and of the sine ([`SCENARIOS`]' order); `None` where the law
    /// estimates no gain.
    estimated: [Option<Axes<f64>>; 2],
}

impl GainCheck {
    fn of(cfg: &Config, estimated: [Option<Axes<f64>>; 2]) -> anyhow::Result<Self> {
        let gain = |m: &trms_core::model::Model| m.g1(0.0) * m.p.kbal;
        Ok(Self {
            truth: gain(&cfg.model()?) / gain(&cfg.controller_model()?),
            estimated,
        })
    }
}

/// What the sample's truth allows on both scenarios, whatever the controller
/// ([`trms_core::reach`]).
#[derive(Debug, Clone, Copy)]
struct Physics {
    /// How the beam can be kept within the bounds from the scenarios' start (the worse).
    reach: Reach,
    /// The beam can rest at both ends of the pitch reference with |duty| <= 1.
    holds_reference: bool,
    /// [`trms_core::reach::level_duty`].
    level_duty: Option<f64>,
}

impl Physics {
    fn within_reach(&self) -> bool {
        self.reach != Reach::Beyond
    }

    /// Both: a sample a controller can be blamed for.
    fn feasible(&self) -> bool {
        self.within_reach() && self.holds_reference
    }
}

#[derive(Serialize)]
struct Percentiles {
    p50: f64,
    p90: f64,
    max: f64,
}

#[derive(Serialize)]
struct Axis {
    h: Percentiles,
    v: Percentiles,
    /// H + V.
    sum: Percentiles,
    /// H + V of the nominal (unperturbed) truth.
    nominal_sum: f64,
}

#[derive(Serialize)]
struct ErrorIndex {
    square: Axis,
    sine: Axis,
}

/// What the physics allows ([`Physics`]), and how the law did where it allows it. A fraction
/// of an empty set is null.
#[derive(Serialize)]
struct Feasible {
    /// Of all samples: the feasible ones.
    fraction: f64,
    /// Of all samples: some probe keeps the beam within the bounds from the start.
    within_reach_fraction: f64,
    /// Of all samples: full main duty alone does (the tail rotor off).
    main_rotor_alone_fraction: f64,
    /// Of all samples: the beam can rest at the references' ends.
    holds_reference_fraction: f64,
    /// Bounded, of the samples within reach (whether or not they hold the references).
    bounded_within_reach_fraction: Option<f64>,
    /// How the law did on the feasible samples.
    #[serde(flatten)]
    law: LawOnFeasible,
    /// The main duty that rests the nominal model level (null if none with |duty| <= 1).
    nominal_level_duty: Option<f64>,
    /// The samples by the main duty that rests their truth level, lowest first, then those
    /// that no |duty| <= 1 rests level.
    by_level_duty: Vec<LevelDutyBand>,
}

/// How the law did on a set of feasible samples; a fraction of none is null.
#[derive(Serialize)]
struct LawOnFeasible {
    /// Bounded, of the feasible samples.
    bounded_fraction: Option<f64>,
    /// Beats the PID, of the feasible samples.
    beats_pid_fraction: Option<f64>,
    /// H + V error index over the feasible samples.
    sum: Option<ScenarioSums>,
}

impl LawOnFeasible {
    /// Of `samples`, the feasible ones only.
    fn of<'a>(samples: impl IntoIterator<Item = &'a Sample>) -> Self {
        let feasible: Vec<&Sample> = samples
            .into_iter()
            .filter(|s| s.physics.feasible())
            .collect();
        let share = |f: fn(&Sample) -> bool| {
            (!feasible.is_empty())
                .then(|| feasible.iter().filter(|s| f(s)).count() as f64 / feasible.len() as f64)
        };
        Self {
            bounded_fraction: share(|s| s.bounded),
            beats_pid_fraction: share(|s| s.beats_pid),
            sum: ScenarioSums::of(&feasible),
        }
    }
}

/// Where [`Feasible::by_level_duty`] cuts: the nominal model's level duty is 0.81, and near 0
/// the thrust map is flattest (a truth hovering there must cross it to move).
const LEVEL_DUTY_EDGES: [f64; 6] = [-1.0, 0.0, 0.3, 0.6, 0.9, 1.0];

#[derive(Serialize)]
struct LevelDutyBand {
    /// `[from, to)` (the last band closed at 1); null for the truths no |duty| <= 1 rests
    /// level.
    level_duty: Option<[f64; 2]>,
    samples: usize,
    feasible: usize,
    /// How the law did on the band's feasible samples.
    #[serde(flatten)]
    law: LawOnFeasible,
}

impl LevelDutyBand {
    fn all(samples: &[Sample]) -> Vec<Self> {
        let last = LEVEL_DUTY_EDGES.len() - 2;
        let mut bands: Vec<Self> = LEVEL_DUTY_EDGES
            .windows(2)
            .enumerate()
            .map(|(i, w)| {
                let inside = |d: f64| (w[0]..w[1]).contains(&d) || (i == last && d == w[1]);
                let of: Vec<&Sample> = samples
                    .iter()
                    .filter(|s| s.physics.level_duty.is_some_and(inside))
                    .collect();
                Self::of(Some([w[0], w[1]]), &of)
            })
            .collect();
        let none: Vec<&Sample> = samples
            .iter()
            .filter(|s| s.physics.level_duty.is_none())
            .collect();
        bands.push(Self::of(None, &none));
        bands
    }

    fn of(level_duty: Option<[f64; 2]>, samples: &[&Sample]) -> Self {
        Self {
            level_duty,
            samples: samples.len(),
            feasible: samples.iter().filter(|s| s.physics.feasible()).count(),
            law: LawOnFeasible::of(samples.iter().copied()),
        }
    }
}

#[derive(Serialize)]
struct ScenarioSums {
    square: Percentiles,
    sine: Percentiles,
}

impl ScenarioSums {
    /// H + V percentiles of `samples`; `None` if there is none.
    fn of(samples: &[&Sample]) -> Option<Self> {
        let sums = |j: usize| {
            samples
                .iter()
                .map(|s| s.law[2 * j] + s.law[2 * j + 1])
                .collect()
        };
        (!samples.is_empty()).then(|| Self {
            square: percentiles(sums(0)),
            sine: percentiles(sums(1)),
        })
    }
}

impl Feasible {
    fn of(samples: &[Sample], nominal_level_duty: Option<f64>) -> Self {
        let share = |n: usize, of: usize| (of > 0).then(|| n as f64 / of as f64);
        let count = |f: &dyn Fn(&Sample) -> bool| samples.iter().filter(|s| f(s)).count();
        let of_all = |n: usize| n as f64 / samples.len().max(1) as f64;
        let feasible = count(&|s| s.physics.feasible());
        Self {
            fraction: of_all(feasible),
            within_reach_fraction: of_all(count(&|s| s.physics.within_reach())),
            main_rotor_alone_fraction: of_all(count(&|s| s.physics.reach == Reach::MainRotorAlone)),
            holds_reference_fraction: of_all(count(&|s| s.physics.holds_reference)),
            bounded_within_reach_fraction: share(
                count(&|s| s.physics.within_reach() && s.bounded),
                count(&|s| s.physics.within_reach()),
            ),
            law: LawOnFeasible::of(samples),
            nominal_level_duty,
            by_level_duty: LevelDutyBand::all(samples),
        }
    }
}

#[derive(Serialize)]
struct Report {
    samples: usize,
    spread: f64,
    seed: u64,
    controller: &'static str,
    model: Belief,
    bounded_fraction: f64,
    beats_pid_fraction: f64,
    /// The samples whose truth a controller can be blamed for ([`Physics::feasible`]).
    feasible: Feasible,
    error_index: ErrorIndex,
    wall_time_s: f64,
}

/// The truth of sample `i`: every knob scaled by its own factor.
fn perturbed(nominal: &Params, seed: u64, i: usize, spread: f64) -> (Params, [f64; 19]) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ (i as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15));
    let mut p = *nominal;
    let mut factors = [1.0; 19];
    for ((_, get), f) in KNOBS.iter().zip(factors.iter_mut()) {
        *f = 1.0 + rng.gen_range(-spread..=spread);
        *get(&mut p) *= *f;
    }
    (p, factors)
}

/// The two scenarios of every sample.
const SCENARIOS: [ScenarioName; 2] = [ScenarioName::Square, ScenarioName::Sine];

/// What `cfg`'s truth allows on both scenarios (probed once per distinct start).
fn physics(cfg: &Config) -> anyhow::Result<Physics> {
    let model = cfg.model()?;
    let bounds = Axes::new(YAW_BOUND, PITCH_BOUND);
    let mut p = Physics {
        reach: Reach::MainRotorAlone,
        holds_reference: true,
        level_duty: reach::level_duty(&model),
    };
    let mut earlier: Option<ScenarioReach> = None;
    for sc in SCENARIOS {
        let r = ScenarioReach::of(cfg, &Scenario::new(sc, &model), bounds, earlier.as_ref())?;
        p.reach = p.reach.max(r.envelope.reach);
        p.holds_reference &= r.holds_reference();
        earlier = Some(r);
    }
    Ok(p)
}

/// What [`run_pair`] tells of one law on both scenarios.
struct LawRuns {
    /// Error indices: square h, v, sine h, v.
    indices: [f64; 4],
    /// Both runs stayed within the bounds, finite.
    bounded: bool,
    /// The thrust gain the law estimated by the end of each scenario.
    thrust_gain: [Option<Axes<f64>>; 2],
}

/// Runs square and sine with `law`.
fn run_pair(cfg: &Config, law: LawKind) -> anyhow::Result<LawRuns> {
    let mut out = [0.0; 4];
    let mut bounded = true;
    let mut thrust_gain = [None; 2];
    for (j, sc) in SCENARIOS.into_iter().enumerate() {
        let (s, _) = simulate(cfg, sc, law, None, false, PlanSolve::Inline)?;
        out[2 * j] = s.indices.error_index.h;
        out[2 * j + 1] = s.indices.error_index.v;
        thrust_gain[j] = s.thrust_gain;
        bounded &= !s.diverged
            && s.max_abs_angle.v <= PITCH_BOUND
            && s.max_abs_angle.h <= YAW_BOUND
            && s.indices.error_index.is_finite();
    }
    Ok(LawRuns {
        indices: out,
        bounded,
        thrust_gain,
    })
}

fn percentiles(mut v: Vec<f64>) -> Percentiles {
    v.sort_by(f64::total_cmp);
    let at = |q: f64| v[((v.len() - 1) as f64 * q).round() as usize];
    Percentiles {
        p50: at(0.5),
        p90: at(0.9),
        max: *v.last().expect("at least one sample"),
    }
}

pub fn run(a: RobustArgs) -> anyhow::Result<()> {
    let law = a.controller;
    if a.samples == 0 && a.sample_config.is_none() {
        bail!("--samples must be at least 1");
    }
    if !(a.spread.is_finite() && (0.0..1.0).contains(&a.spread)) {
        bail!("--spread must be in [0, 1), got {}", a.spread);
    }
    let start = std::time::Instant::now();
    let base = load_config(a.config.as_deref())?;
    let nominal = base.controller_params();
    let sample = |i: usize| {
        let (truth, factors) = perturbed(&nominal, a.seed, i, a.spread);
        let belief = match a.model {
            Belief::Nominal => nominal,
            Belief::Truth => truth,
        };
        let cfg = Config {
            plant: truth,
            model: ParamsOverride::all(&belief),
            ..base
        };
        (i, cfg, factors)
    };
    if let Some(i) = a.sample_config {
        let (_, cfg, _) = sample(i);
        cfg.validate().with_context(|| format!("sample {i}"))?;
        print!("{}", cfg.to_toml_string());
        return Ok(());
    }
    let configs: Vec<(usize, Config, [f64; 19])> = (0..a.samples).map(sample).collect();
    for (i, c, _) in &configs {
        c.validate().with_context(|| format!("sample {i}"))?;
    }
    // Two runs per job (law, PID) so both cores stay busy. The bar is drawn on a terminal
    // only (stderr), never into --json.
    let bar = indicatif::ProgressBar::new(configs.len() as u64);
    let results = par_map(&configs, |(i, cfg, _)| -> anyhow::Result<Sample> {
        let ours = run_pair(cfg, law)?;
        let pid = run_pair(cfg, LawKind::Pid)?.indices;
        bar.inc(1);
        let sum = |x: &[f64; 4], j: usize| x[2 * j] + x[2 * j + 1];
        Ok(Sample {
            index: *i,
            law: ours.indices,
            pid,
            bounded: ours.bounded,
            beats_pid: (0..2).all(|j| sum(&ours.indices, j) < sum(&pid, j)),
            physics: physics(cfg)?,
            thrust_gain: GainCheck::of(cfg, ours.thrust_gain)?,
        })
    });
    bar.finish_and_clear();
    let samples: Vec<Sample> = results.into_iter().collect::<anyhow::Result<_>>()?;
    let nominal_run = run_pair(&base, law)?.indices;
    let n = samples.len() as f64;
    let col = |j: usize| samples.iter().map(|s| s.law[j]).collect::<Vec<f64>>();
    let sums = |j: usize| {
        samples
            .iter()
            .map(|s| s.law[2 * j] + s.law[2 * j + 1])
            .collect::<Vec<f64>>()
    };
    let axis = |j: usize| Axis {
        h: percentiles(col(2 * j)),
        v: percentiles(col(2 * j + 1)),
        sum: percentiles(sums(j)),
        nominal_sum: nominal_run[2 * j] + nominal_run[2 * j + 1],
    };
    let report = Report {
        samples: samples.len(),
        spread: a.spread,
        seed: a.seed,
        controller: law.name(),
        model: a.model,
        bounded_fraction: samples.iter().filter(|s| s.bounded).count() as f64 / n,
        beats_pid_fraction: samples.iter().filter(|s| s.beats_pid).count() as f64 / n,
        feasible: Feasible::of(&samples, reach::level_duty(&base.controller_model()?)),
        error_index: ErrorIndex {
            square: axis(0),
            sine: axis(1),
        },
        wall_time_s: start.elapsed().as_secs_f64(),
    };
    if let Some(dir) = &a.out {
        write_out(dir, &configs, &samples, &report)?;
    }
    if a.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        print_human(&report);
    }
    Ok(())
}

fn print_human(r: &Report) {
    println!(
        "{} samples, parameters +-{:.0} % (seed {}), {}, model {}: bounded {:.1} %, beats PID {:.1} % ({:.1} s)",
        r.samples,
        r.spread * 100.0,
        r.seed,
        r.controller,
        match r.model {
            Belief::Nominal => "nominal",
            Belief::Truth => "= truth",
        },
        r.bounded_fraction * 100.0,
        r.beats_pid_fraction * 100.0,
        r.wall_time_s
    );
    let f = &r.feasible;
    let pct = |x: Option<f64>| x.map_or("-".to_string(), |x| format!("{:.1} %", x * 100.0));
    println!(
        "  physics: within the probes' reach {:.1} % (by the main rotor alone {:.1} %), of those bounded {}; holds the references {:.1} %",
        f.within_reach_fraction * 100.0,
        f.main_rotor_alone_fraction * 100.0,
        pct(f.bounded_within_reach_fraction),
        f.holds_reference_fraction * 100.0,
    );
    println!(
        "  feasible (both) {:.1} %: of those, bounded {}, beats PID {}{}",
        f.fraction * 100.0,
        pct(f.law.bounded_fraction),
        pct(f.law.beats_pid_fraction),
        f.law.sum.as_ref().map_or(String::new(), |s| format!(
            ", H+V p90 square {:.1}, sine {:.1}",
            s.square.p90, s.sine.p90
        )),
    );
    println!(
        "  by the main duty that rests the truth level (the model's: {}):",
        f.nominal_level_duty
            .map_or("none".to_string(), |d| format!("{d:.2}"))
    );
    for b in &f.by_level_duty {
        let band = b.level_duty.map_or("none in ±1".to_string(), |[lo, hi]| {
            format!("{lo:+.1}..{hi:+.1}")
        });
        println!(
            "    {band}: {:3} samples, {:3} feasible; of those bounded {}, beats PID {}{}",
            b.samples,
            b.feasible,
            pct(b.law.bounded_fraction),
            pct(b.law.beats_pid_fraction),
            b.law.sum.as_ref().map_or(String::new(), |s| format!(
                ", H+V p50 / p90 square {:.0} / {:.0}, sine {:.0} / {:.0}",
                s.square.p50, s.square.p90, s.sine.p50, s.sine.p90
            )),
        );
    }
    for (name, a) in [
        ("square", &r.error_index.square),
        ("sine", &r.error_index.sine),
    ] {
        println!(
            "  {name:<7} H+V p50 {:.1}  p90 {:.1} ({:.2}x nominal {:.1})  max {:.1};  H p90 {:.1}, V p90 {:.1}",
            a.sum.p50,
            a.sum.p90,
            a.sum.p90 / a.nominal_sum,
            a.nominal_sum,
            a.sum.max,
            a.h.p90,
            a.v.p90
        );
    }
}

/// The reach column's words.
fn reach_name(r: Reach) -> &'static str {
    match r {
        Reach::MainRotorAlone => "main-rotor",
        Reach::WithTailKick => "tail-kick",
        Reach::Beyond => "beyond",
    }
}

fn write_out(
    dir: &std::path::Path,
    configs: &[(usize, Config, [f64; 19])],
    samples: &[Sample],
    report: &Report,
) -> anyhow::Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    let path = dir.join("summary.json");
    std::fs::write(&path, serde_json::to_string_pretty(report)? + "\n")
        .with_context(|| format!("cannot write {}", path.display()))?;
    let path = dir.join("samples.csv");
    let mut w = csv::Writer::from_path(&path)
        .with_context(|| format!("cannot write {}", path.display()))?;
    let mut header: Vec<String> = vec!["sample".into()];
    header.extend(KNOBS.iter().map(|(n, _)| format!("factor_{n}")));
    for who in ["law", "pid"] {
        for c in ["square_h", "square_v", "sine_h", "sine_v"] {
            header.push(format!("{who}_{c}"));
        }
    }
    header.extend(
        [
            "bounded",
            "beats_pid",
            "reach",
            "holds_reference",
            "level_duty",
            "truth_thrust_gain_h",
            "truth_thrust_gain_v",
            "law_square_thrust_gain_h",
            "law_square_thrust_gain_v",
            "law_sine_thrust_gain_h",
            "law_sine_thrust_gain_v",
        ]
        .map(String::from),
    );
    w.write_record(&header)?;
    for ((_, _, factors), s) in configs.iter().zip(samples) {
        let mut rec: Vec<String> = vec![s.index.to_string()];
        rec.extend(factors.iter().map(|f| format!("{f:.6}")));
        rec.extend(s.law.iter().chain(&s.pid).map(|x| format!("{x:.4}")));
        rec.extend(
            [s.bounded, s.beats_pid]
                .map(|b| b.to_string())
                .into_iter()
                .chain([
                    reach_name(s.physics.reach).to_string(),
                    s.physics.holds_reference.to_string(),
                    // Empty where no |duty| <= 1 rests the truth level.
                    s.physics
                        .level_duty
                        .map_or(String::new(), |d| format!("{d:.4}")),
                ]),
        );
        let g = &s.thrust_gain;
        rec.extend([g.truth.h, g.truth.v].map(|x| format!("{x:.4}")));
        // Empty where the law estimates no gain.
        for e in g.estimated {
            rec.extend(
                [e.map(|e| e.h), e.map(|e| e.v)]
                    .map(|x| x.map_or(String::new(), |x| format!("{x:.4}"))),
            );
        }
        w.write_record(&rec)?;
    }
    w.flush()?;
    let sums = |j: usize| -> Vec<f64> {
        samples
            .iter()
            .map(|s| s.law[2 * j] + s.law[2 * j + 1])
            .collect()
    };
    plot::histogram(
        &dir.join("error-index-hist.png"),
        &format!(
            "{} samples, parameters +-{:.0} %: H + V error index ({}{})",
            report.samples,
            report.spread * 100.0,
            report.controller,
            if report.model == Belief::Truth {
                ", model = truth"
            } else {
                ""
            }
        ),
        &[
            (
                "square".to_string(),
                sums(0),
                report.error_index.square.nominal_sum,
            ),
            (
                "sine".to_string(),
                sums(1),
                report.error_index.sine.nominal_sum,
            ),
        ],
    )
}
