//! `trms bench compare`: the whole stack (`trms run`, logger included) against the bare loop
//! (`trms bench loop`: the same services without the logger), for each waiting strategy and
//! real-time priority, alternated within the same minutes over several rounds; then the
//! lockstep throughput of the stack against the bare loop back-to-back. One Markdown report.
//! Both sides are configurations of the same code.

use super::{launcher, spec};
use anyhow::{bail, Context};
use clap::Args;
use std::fmt::Write;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use trms_bench::driver::{run_loop, LoopResult};
use trms_bench::report::Machine;
use trms_contract::run::RunSummary;
use trms_contract::stack::{Mode, StackConfig, Transport, Wait};
use trms_contract::summary::LatencySummary;
use trms_core::scenario::ScenarioName;

#[derive(Args)]
pub struct CompareArgs {
    /// Seconds of each run (the bare loop's raw timer runs as long again).
    #[arg(long, default_value_t = 60.0)]
    duration: f64,
    /// Rounds; each round runs every configuration once, in alternating order.
    #[arg(long, default_value_t = 2)]
    rounds: usize,
    /// Waiting strategies to compare.
    #[arg(long, value_enum, value_delimiter = ',', default_value = "block,timed")]
    waits: Vec<Wait>,
    /// SCHED_FIFO priorities of the loop threads to compare (0: SCHED_OTHER).
    #[arg(long, value_delimiter = ',', default_value = "0")]
    rt_priorities: Vec<u8>,
    #[arg(long, value_enum, default_value = "sine")]
    scenario: ScenarioName,
    /// Report directory (default runs/bench-compare-<pid>).
    #[arg(long)]
    out: Option<PathBuf>,
}

/// One measured configuration of one round.
#[derive(serde::Serialize)]
struct Pair {
    round: usize,
    wait: Wait,
    rt_priority: u8,
    stack_e2e: LatencySummary,
    stack_misses: u64,
    stack_fifo: Option<u8>,
    bare: LoopResult,
}

/// Runs the stack for `duration` s with `wait` and `prio` into `dir`.
fn stack_run(
    a: &CompareArgs,
    mode: Mode,
    wait: Wait,
    prio: u8,
    dir: &Path,
) -> anyhow::Result<RunSummary> {
    let mut cfg = StackConfig::default();
    cfg.stack.wait = wait;
    cfg.stack.rt_priority = prio;
    std::fs::create_dir_all(dir)?;
    let cfg_path = dir.join("compare.toml");
    std::fs::write(&cfg_path, cfg.to_toml_string())?;
    let exe = std::env::current_exe()?;
    let o = Command::new(exe)
        .args(["run", "--scenario", a.scenario.name(), "--json"])
        .args(["--mode", mode.name(), "--duration", &a.duration.to_string()])
        .arg("--config")
        .arg(&cfg_path)
        .arg("--out")
        .arg(dir.join("run"))
        .stdin(Stdio::null())
        .stderr(Stdio::inherit())
        .output()
        .context("start trms run")?;
    if !o.status.success() {
        bail!("trms run ({}, priority {prio}) failed", wait.name());
    }
    serde_json::from_slice(&o.stdout).context("trms run's summary")
}

pub fn run(a: CompareArgs) -> anyhow::Result<()> {
    if !(a.duration.is_finite() && a.duration > 0.0) || a.rounds == 0 || a.waits.is_empty() {
        bail!("--duration must be positive and --rounds, --waits non-empty");
    }
    let out = a
        .out
        .clone()
        .unwrap_or_else(|| PathBuf::from(format!("runs/bench-compare-{}", std::process::id())));
    std::fs::create_dir_all(&out)?;
    let l = launcher()?;
    let configs: Vec<(Wait, u8)> = a
        .rt_priorities
        .iter()
        .flat_map(|p| a.waits.iter().map(move |w| (*w, *p)))
        .collect();
    let bar = indicatif::ProgressBar::new((a.rounds * configs.len() * 2 + 2) as u64);
    let mut pairs = Vec::new();
    for round in 0..a.rounds {
        // Alternate the order between rounds, and the stack and the bare loop within one.
        let mut order = configs.clone();
        if round % 2 == 1 {
            order.reverse();
        }
        for (i, (wait, prio)) in order.into_iter().enumerate() {
            let tag = format!("{}-p{prio}-r{round}", wait.name());
            bar.set_message(tag.clone());
            let mut bare_spec = spec(Transport::Iceoryx2, wait, 1000.0, a.duration, 0, 1, 50);
            bare_spec.rt_priority = prio;
            let bare_first = (round + i) % 2 == 1;
            let mut bare = None;
            if bare_first {
                bare = Some(run_loop(bare_spec.clone(), &l, &mut |_| {})?);
                bar.inc(1);
            }
            let s = stack_run(
                &a,
                Mode::Realtime,
                wait,
                prio,
                &out.join(format!("stack-{tag}")),
            )?;
            bar.inc(1);
            let bare = match bare {
                Some(b) => b,
                None => {
                    let b = run_loop(bare_spec, &l, &mut |_| {})?;
                    bar.inc(1);
                    b
                }
            };
            bare.write(&out.join(format!("bare-{tag}")))?;
            pairs.push(Pair {
                round,
                wait,
                rt_priority: prio,
                stack_e2e: s.latency_us.e2e,
                stack_misses: s.deadline_misses,
                stack_fifo: s.fifo_priority,
                bare: bare.result,
            });
        }
    }
    bar.set_message("lockstep throughput");
    let lock = stack_run(
        &a,
        Mode::Lockstep,
        Wait::Block,
        0,
        &out.join("stack-lockstep"),
    )?;
    bar.inc(1);
    let b2b = run_loop(
        spec(Transport::Iceoryx2, Wait::Block, 0.0, a.duration, 0, 1, 50),
        &l,
        &mut |_| {},
    )?;
    b2b.write(&out.join("bare-b2b"))?;
    bar.finish_and_clear();
    let md = markdown(&a, &pairs, lock.cycles_per_s, b2b.result.cycles_per_s);
    std::fs::write(out.join("report.md"), &md)?;
    trms_contract::summary::write_json(&out, "results.json", &pairs)?;
    print!("{md}");
    Ok(())
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    if v.is_empty() {
        f64::NAN
    } else {
        v[v.len() / 2]
    }
}

fn markdown(a: &CompareArgs, pairs: &[Pair], lock_cps: f64, b2b_cps: f64) -> String {
    let m = Machine::here();
    let mut s = String::new();
    let _ = writeln!(
        s,
        "# The stack against the bare loop, by waiting strategy\n\nMeasured {} on {} ({} cores), Linux {}. Command: `trms bench compare --duration {} --rounds {} --waits {} --rt-priorities {}`. Stack: `trms run --scenario {}` (all four services); bare loop: `trms bench loop --transport iceoryx2` (the same services, no logger), each followed by the raw timer. Alternated in the same minutes.\n",
        m.date_utc, m.cpu, m.cores, m.kernel, a.duration, a.rounds,
        a.waits.iter().map(|w| w.name()).collect::<Vec<_>>().join(","),
        a.rt_priorities.iter().map(|p| p.to_string()).collect::<Vec<_>>().join(","),
        a.scenario.name()
    );
    let _ = writeln!(s, "| round | wait | priority (granted) | stack e2e p50 / p99 us | misses | bare e2e p50 / p99 us | misses | raw timer misses | stack/bare p50 | CPU (bare) |\n|---|---|---|---|---|---|---|---|---|---|");
    for p in pairs {
        let b = &p.bare;
        let _ = writeln!(
            s,
            "| {} | {} | {} ({}) | {:.1} / {:.1} | {} | {:.1} / {:.1} | {} | {} | {:.2}x | {:.0} % |",
            p.round + 1,
            p.wait.name(),
            p.rt_priority,
            p.stack_fifo.map_or("no".into(), |f| f.to_string()),
            p.stack_e2e.p50,
            p.stack_e2e.p99,
            p.stack_misses,
            b.e2e_us.p50,
            b.e2e_us.p99,
            b.deadline_misses,
            b.raw_timer_deadline_misses.unwrap_or(0),
            p.stack_e2e.p50 / b.e2e_us.p50,
            100.0 * b.cpu_share
        );
    }
    let _ = writeln!(
        s,
        "\n## Targets (medians over the rounds)\n\n| target | measured | verdict |\n|---|---|---|"
    );
    let verdict = |ok: bool| if ok { "met" } else { "**not met**" };
    for prio in &a.rt_priorities {
        let of = |w: Wait| -> Vec<&Pair> {
            pairs
                .iter()
                .filter(|p| p.wait == w && p.rt_priority == *prio)
                .collect()
        };
        let med = |v: &[&Pair], f: &dyn Fn(&Pair) -> f64| median(v.iter().map(|p| f(p)).collect());
        for w in &a.waits {
            let v = of(*w);
            let r = med(&v, &|p| p.stack_e2e.p50 / p.bare.e2e_us.p50);
            let _ = writeln!(
                s,
                "| priority {prio}, {}: stack and bare loop within 1.1x at p50 | {r:.2}x | {} |",
                w.name(),
                verdict((1.0 / 1.1..=1.1).contains(&r))
            );
        }
        let (b, t) = (of(Wait::Block), of(Wait::Timed));
        if !b.is_empty() && !t.is_empty() {
            let p50 = med(&t, &|p| p.stack_e2e.p50) / med(&b, &|p| p.stack_e2e.p50);
            let p99 = med(&t, &|p| p.stack_e2e.p99) / med(&b, &|p| p.stack_e2e.p99);
            let (mt, mb) = (
                med(&t, &|p| p.stack_misses as f64),
                med(&b, &|p| p.stack_misses as f64),
            );
            let _ = writeln!(
                s,
                "| priority {prio}: stack timed e2e p50 <= 0.5x block | {p50:.2}x | {} |",
                verdict(p50 <= 0.5)
            );
            let _ = writeln!(
                s,
                "| priority {prio}: stack timed e2e p99 no worse than block | {p99:.2}x | {} |",
                verdict(p99 <= 1.0)
            );
            let _ = writeln!(s, "| priority {prio}: stack timed deadline misses no more than block | {mt} vs {mb} | {} |", verdict(mt <= mb));
        }
    }
    let thr = lock_cps / b2b_cps;
    let _ = writeln!(s, "| lockstep throughput with the logger >= 90 % of the bare loop back-to-back | {lock_cps:.0} vs {b2b_cps:.0} cycles/s: {:.0} % | {} |", 100.0 * thr, verdict(thr >= 0.9));
    s
}
