//! `trms soak`: one realtime run of the stack, supervised as in production, for minutes to
//! hours under a seeded random schedule of faults (kills and stops of every service, rogue
//! publishers, a CPU hog, a logger on a full disk, failing rig reads and writes), with a live
//! progress line; then, per fault kind, detection and recovery, and the invariants: nothing
//! invalid applied, no crash of a service that was not faulted, every tick logged or
//! accounted for, nothing accumulating (descriptors, memory, shared-memory entries).

mod inject;
mod sample;
pub mod schedule;

use crate::cmd::run::{execute, Plan};
use anyhow::Context;
use clap::Args;
use inject::{Injected, Injector};
use sample::Sampler;
use schedule::FaultKind;
use serde::Serialize;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use trms_contract::run::{EpisodeReport, RunSummary};
use trms_contract::stack::{Mode, StackConfig};
use trms_contract::summary::{Episode, PlantSummary, Resumed};
use trms_contract::topic::ServiceId;
use trms_core::control::LawKind;
use trms_core::gate::SafeCause;
use trms_core::scenario::ScenarioName;
use trms_core::sim::TrajectoryRow;

#[derive(Args)]
pub struct SoakArgs {
    /// Seconds of realtime run (minutes to hours).
    #[arg(long)]
    duration: f64,
    /// Seed of the fault schedule (the same seed gives the same schedule).
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Fault kinds to inject (default: all).
    #[arg(long, value_enum, value_delimiter = ',')]
    faults: Option<Vec<FaultKind>>,
    /// Faults per minute (on average; every kind in turn).
    #[arg(long, default_value_t = 2.0)]
    rate: f64,
    /// Stack configuration to start from (default: the built-in one).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Run directory (default runs/soak-<seed>-<pid>).
    #[arg(long)]
    out: Option<PathBuf>,
    #[arg(long)]
    json: bool,
}

/// Percentiles of a set (None when it is empty).
#[derive(Debug, Clone, Copy, Default, Serialize)]
pub struct P3 {
    pub p50: Option<f64>,
    pub p99: Option<f64>,
    pub max: Option<f64>,
}

fn p3(mut v: Vec<f64>) -> P3 {
    v.sort_by(f64::total_cmp);
    let q = |p: f64| (!v.is_empty()).then(|| v[((v.len() - 1) as f64 * p).round() as usize]);
    P3 {
        p50: q(0.5),
        p99: q(0.99),
        max: q(1.0),
    }
}

#[derive(Debug, Clone, Default, Serialize)]
pub struct KindReport {
    pub count: usize,
    /// Injected but not carried out (the target was between restarts).
    pub not_injected: usize,
    /// Faults that put the plant in its safe state (an episode or a restart's outage).
    pub episodes: usize,
    pub detection_ticks: P3,
    /// From the plant's exit from the safe state (the service back) to the error back inside
    /// the band it held before the fault and staying there for a second (the fault report's
    /// `settled`: the first return alone is 0 whenever the error had not left the band yet).
    pub recovery_s: P3,
    /// The fault report's first return into the band (0 when the error had not left it yet
    /// at the exit), beside the recovery for comparison.
    pub first_return_s: P3,
    /// Episodes whose error was not back in its band within the fault report's horizon.
    pub not_recovered: usize,
    /// Episodes whose settling the next episode cut short (not judged).
    pub recovery_cut_by_next_episode: usize,
}

/// One kind's counts and the samples of its percentiles, while the faults are matched.
#[derive(Default)]
struct KindSamples {
    report: KindReport,
    detection: Vec<f64>,
    recovery: Vec<f64>,
    first_return: Vec<f64>,
}

#[derive(Debug, Clone, Serialize)]
pub struct SoakReport {
    pub duration_s: f64,
    pub seed: u64,
    pub rate_per_min: f64,
    pub faults: BTreeMap<FaultKind, KindReport>,
    pub invalid_commands_applied: u64,
    pub unaccounted_ticks: u64,
    /// Ticks the logger said it could not assemble (`lost-ticks.csv`): accounted for, since
    /// the log says where it has a hole, but rows missing all the same.
    pub logger_lost_ticks: u64,
    /// Of those, the ticks outside every fault and plant episode: lost because the logger
    /// fell behind (it is SCHED_OTHER by design), not to a fault.
    pub logger_lost_outside_faults: u64,
    pub unfaulted_crashes: u64,
    pub leaks: sample::Growth,
    /// Safe-state episodes no fault explains (the VM's own stalls).
    pub unexplained_episodes: usize,
    /// The slowest detection of a fault that took the commands away (a stage killed or
    /// stopped), ticks.
    pub worst_command_loss_detection: Option<f64>,
    pub cycles: u64,
    pub restarts: BTreeMap<ServiceId, u32>,
    pub run_dir: PathBuf,
}

/// Live figures from the plant's checkpoint: (safe-state entries, worst detection, t0).
pub fn live_counters(run: &Path) -> Option<(u64, u64, u64)> {
    let text = std::fs::read_to_string(trms_contract::checkpoint::path(run)).ok()?;
    let c: trms_contract::checkpoint::Checkpoint = serde_json::from_str(&text).ok()?;
    Some((
        c.counters.gate.safe_entries,
        c.counters.gate.max_detection,
        c.t0_ns,
    ))
}

pub fn run(a: SoakArgs) -> anyhow::Result<()> {
    if !(a.duration.is_finite() && a.duration >= 30.0) {
        anyhow::bail!("--duration must be at least 30 s, got {}", a.duration);
    }
    if !(a.rate.is_finite() && a.rate > 0.0 && a.rate <= 15.0) {
        anyhow::bail!(
            "--rate must be between 0 and 15 faults a minute, got {}",
            a.rate
        );
    }
    let kinds = a.faults.clone().unwrap_or_else(|| FaultKind::ALL.to_vec());
    let plan = schedule::plan(a.seed, a.duration, a.rate, &kinds);
    let mut cfg = match &a.config {
        Some(p) => StackConfig::load(p)?,
        None => StackConfig::default(),
    };
    // The rig's failures are windows of run time, known before the start.
    for f in &plan {
        let w = [f.at_s, f.at_s + f.duration_ms as f64 / 1000.0];
        match f.kind {
            FaultKind::RigRead => cfg.stack.io_faults.read_failures.push(w),
            FaultKind::RigWrite => cfg.stack.io_faults.write_failures.push(w),
            _ => {}
        }
    }
    let out = a
        .out
        .clone()
        .unwrap_or_else(|| PathBuf::from(format!("runs/soak-{}-{}", a.seed, std::process::id())));
    let run_plan = Plan::new(
        cfg,
        Some(Mode::Realtime),
        ScenarioName::Stabilize,
        LawKind::SmdoSmc,
        Some(a.duration),
        Some(out),
    )?;
    trms_contract::summary::write_json(&run_plan.out, "soak-plan.json", &plan)?;
    let sampler = Sampler::new(run_plan.cfg.stack.iceoryx_prefix.clone());
    let mut inj = Injector::new(run_plan.out.clone(), plan.clone(), sampler, a.duration);
    let result = execute(&run_plan, &mut inj);
    inj.finish();
    let (summary, rows) = result.context("the soak's run")?;
    let report = analyse(&a, &run_plan, &summary, &rows, &inj)?;
    trms_contract::summary::write_json(&run_plan.out, "soak.json", &report)?;
    std::fs::write(
        run_plan.out.join("soak.md"),
        markdown(&report, &inj.injected),
    )?;
    if a.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        print!("{}", markdown(&report, &inj.injected));
    }
    let broken = violations(&report, run_plan.cfg.stack.max_missed_commands);
    if !broken.is_empty() {
        anyhow::bail!("the soak broke its invariants: {}", broken.join("; "));
    }
    Ok(())
}

/// Leak growth over a run (first fifth against last fifth, per service) above which a soak
/// fails: a descriptor or two comes and goes with a restart's timing, a leak grows per fault.
const LEAK_SLACK: i64 = 2;

/// What the soak promises, each broken promise in words (empty: the run kept them all).
fn violations(r: &SoakReport, max_missed_commands: u32) -> Vec<String> {
    let mut v = Vec::new();
    let mut nonzero = |what: &str, n: u64| {
        if n > 0 {
            v.push(format!("{what} {n}"));
        }
    };
    nonzero("invalid commands applied", r.invalid_commands_applied);
    nonzero("unaccounted ticks", r.unaccounted_ticks);
    nonzero("crashes of unfaulted services", r.unfaulted_crashes);
    if let Some(d) = r.worst_command_loss_detection {
        if d > f64::from(max_missed_commands) {
            v.push(format!(
                "a command loss detected after {d} ticks (max_missed_commands {max_missed_commands})"
            ));
        }
    }
    for (what, g) in [
        ("descriptors", r.leaks.fds),
        ("shared-memory entries", r.leaks.shm_entries),
    ] {
        if g > LEAK_SLACK {
            v.push(format!("{what} grew by {g}"));
        }
    }
    v
}

/// The tick of a monotonic instant on the run's schedule.
fn tick_of(at_ns: u64, t0_ns: u64, period_ns: u64) -> u64 {
    at_ns.saturating_sub(t0_ns) / period_ns.max(1)
}

fn service_faulted(kind: FaultKind) -> Option<ServiceId> {
    use FaultKind::*;
    match kind {
        KillPlant | StopPlant => Some(ServiceId::Plant),
        KillObserver | StopObserver => Some(ServiceId::Observer),
        KillController | StopController => Some(ServiceId::Controller),
        KillLogger | StopLogger | DiskFull => Some(ServiceId::Logger),
        _ => None,
    }
}

fn analyse(
    a: &SoakArgs,
    plan: &Plan,
    summary: &RunSummary,
    rows: &[TrajectoryRow],
    inj: &Injector,
) -> anyhow::Result<SoakReport> {
    let plant: PlantSummary = trms_contract::summary::read(&plan.out, 0)?;
    let dt = plan.cfg.core.loop_.dt();
    let period_ns = (dt * 1e9).round() as u64;
    let t0 = inj
        .t0_ns
        .context("the plant never published its schedule")?;
    // The plant's episodes, and each restart's outage as an episode of its own.
    let mut eps: Vec<Episode> = plant.episodes.clone();
    eps.extend(plant.resumes.iter().map(|r| Episode {
        last_valid_tick: r.from_tick,
        entry_tick: r.from_tick,
        detection_ticks: 0,
        exit_tick: Some(r.at_tick),
        cause: SafeCause::Restart,
    }));
    eps.sort_by_key(|e| e.last_valid_tick);
    let judged = crate::faults::report(&eps, rows, dt).per_episode;
    let lost = crate::cmd::run::read_lost_ticks(&plan.out)?;
    let seqs: Vec<u64> = rows.iter().map(|r| r.seq).collect();
    let last = seqs.last().copied().unwrap_or(0);
    let windows = fault_windows(
        &plant.resumes,
        &plant.episodes,
        &inj.injected,
        t0,
        period_ns,
        last,
    );
    let acc = accounting(&seqs, &windows, &lost);
    let mut used = vec![false; judged.len()];
    let mut by_kind: BTreeMap<FaultKind, KindSamples> = BTreeMap::new();
    for f in &inj.injected {
        let e = by_kind.entry(f.planned.kind).or_default();
        e.report.count += 1;
        if f.error.is_some() {
            e.report.not_injected += 1;
            continue;
        }
        let at = match f.planned.kind {
            FaultKind::RigRead | FaultKind::RigWrite => (f.planned.at_s / dt).round() as u64,
            _ => tick_of(f.at_ns, t0, period_ns),
        };
        let until = at + f.planned.duration_ms * 1_000_000 / period_ns + 400;
        let hit = judged
            .iter()
            .enumerate()
            .position(|(i, j)| !used[i] && explains(j, at, until));
        if let Some(i) = hit {
            used[i] = true;
            let j = &judged[i];
            e.report.episodes += 1;
            e.detection.push(j.detection_ticks as f64);
            e.first_return.extend(j.recovery_s);
            match j.settled_s {
                Some(r) => e.recovery.push(r),
                None if j.settling_cut_by_next_episode => {
                    e.report.recovery_cut_by_next_episode += 1
                }
                None => e.report.not_recovered += 1,
            }
        }
    }
    let worst_command_loss_detection = by_kind
        .iter()
        .filter(|(k, _)| k.loses_commands())
        .flat_map(|(_, v)| v.detection.iter().copied())
        .reduce(f64::max);
    let faults = by_kind
        .into_iter()
        .map(|(k, e)| {
            let mut r = e.report;
            r.detection_ticks = p3(e.detection);
            r.recovery_s = p3(e.recovery);
            r.first_return_s = p3(e.first_return);
            (k, r)
        })
        .collect();
    Ok(SoakReport {
        duration_s: a.duration,
        seed: a.seed,
        rate_per_min: a.rate,
        faults,
        invalid_commands_applied: plant.gate.invalid_applied,
        unaccounted_ticks: acc.unaccounted,
        logger_lost_ticks: lost.iter().map(|(a, b)| b + 1 - a).sum(),
        logger_lost_outside_faults: acc.lost_outside_faults,
        unfaulted_crashes: unfaulted(inj),
        leaks: inj.sampler.growth(),
        unexplained_episodes: used.iter().filter(|u| !**u).count(),
        worst_command_loss_detection,
        cycles: summary.cycles,
        restarts: summary.faults.restarts.clone(),
        run_dir: plan.out.clone(),
    })
}

/// Whether a fault at tick `at` that lasts until `until` explains the episode. A plant's
/// restart resumes from its checkpoint, up to a second before the kill: its outage began
/// before the fault, so it is matched by overlap; any other episode begins after the fault.
fn explains(j: &EpisodeReport, at: u64, until: u64) -> bool {
    if j.last_valid_tick > until {
        return false;
    }
    match j.cause {
        SafeCause::Restart => j.exit_tick.is_none_or(|x| x + 5 >= at),
        _ => j.last_valid_tick + 5 >= at,
    }
}

/// Restarts of a service no fault of the schedule hit in the 15 s before.
fn unfaulted(inj: &Injector) -> u64 {
    let start = inj.started_ns;
    inj.restarts
        .iter()
        .filter(|ev| {
            let at = start + (ev.at_s * 1e9) as u64;
            !inj.injected.iter().any(|f| {
                service_faulted(f.planned.kind) == Some(ev.service)
                    && f.at_ns <= at
                    && at - f.at_ns < 15_000_000_000
            })
        })
        .count() as u64
}

/// How every tick the plant ran is accounted for.
struct Accounting {
    /// Ticks that no trajectory segment holds, outside the faults that lose rows by design
    /// (a stage or the logger down, a failed sensor read, a full disk), outside the plant's
    /// own outages, outside its safe-state episodes (ticks it counted as missing) and outside
    /// the ranges the logger said it lost.
    unaccounted: u64,
    /// Ticks the logger said it lost outside every fault and plant episode: what it lost by
    /// falling behind (its subscriber buffers overwritten), not to a fault.
    lost_outside_faults: u64,
}

/// `seqs`: the ticks the trajectory holds, ascending; `windows`: where rows are missing by
/// design ([`fault_windows`]); `lost`: the logger's own ranges.
fn accounting(seqs: &[u64], windows: &[(u64, u64)], lost: &[(u64, u64)]) -> Accounting {
    let last = seqs.last().copied().unwrap_or(0);
    let inside = |k: u64, w: &[(u64, u64)]| w.iter().any(|(a, b)| k >= *a && k <= *b);
    let have: std::collections::HashSet<u64> = seqs.iter().copied().collect();
    Accounting {
        unaccounted: (0..=last)
            .filter(|k| !have.contains(k) && !inside(*k, windows) && !inside(*k, lost))
            .count() as u64,
        lost_outside_faults: lost
            .iter()
            .flat_map(|(a, b)| *a..=*b)
            .filter(|k| !inside(*k, windows))
            .count() as u64,
    }
}

/// The tick ranges in which rows are missing by design: the plant's outages and safe-state
/// episodes, and each injected fault that takes a stage, the logger or a sensor away.
fn fault_windows(
    resumes: &[Resumed],
    episodes: &[Episode],
    injected: &[Injected],
    t0: u64,
    period_ns: u64,
    last: u64,
) -> Vec<(u64, u64)> {
    let mut windows: Vec<(u64, u64)> = resumes
        .iter()
        .map(|r| (r.from_tick.saturating_sub(30), r.at_tick + 30))
        .collect();
    // The plant's own safe-state episodes: a tick whose command never came has no row (the
    // logger assembles a row from a tick's three samples), and the plant counted it missing.
    windows.extend(episodes.iter().map(|e| {
        (
            e.last_valid_tick,
            e.exit_tick.unwrap_or(last).max(e.entry_tick),
        )
    }));
    for f in injected.iter().filter(|f| f.error.is_none()) {
        use FaultKind::*;
        let at = tick_of(f.at_ns, t0, period_ns);
        let d = f.planned.duration_ms * 1_000_000 / period_ns;
        let (a, b) = match f.planned.kind {
            // Stages and the logger are back within a second; what they miss is gone.
            KillPlant | KillObserver | KillController | KillLogger => (at, at + 3000),
            StopPlant | StopObserver | StopController | StopLogger | DiskFull => {
                (at, at + d + 3000)
            }
            RigRead => {
                let at = (f.planned.at_s * 1000.0) as u64;
                (at, at + d + 60)
            }
            _ => continue,
        };
        windows.push((a.saturating_sub(30), b));
    }
    windows
}

fn markdown(r: &SoakReport, injected: &[Injected]) -> String {
    use std::fmt::Write;
    let mut s = String::new();
    let _ = writeln!(
        s,
        "# Soak: {:.0} s, seed {}, {} faults a minute\n\n{} faults injected, {} cycles; restarts {:?}.\n\n| fault | count | episodes | detection p50 / p99 / max [ticks] | recovery p50 / p99 / max [s] | first return p99 [s] | not recovered / cut short |\n|---|---|---|---|---|---|---|",
        r.duration_s,
        r.seed,
        r.rate_per_min,
        injected.len(),
        r.cycles,
        r.restarts
    );
    let f = |x: Option<f64>| x.map_or("-".to_string(), |v| format!("{v:.3}"));
    for (k, v) in &r.faults {
        let _ = writeln!(
            s,
            "| {} | {}{} | {} | {} / {} / {} | {} / {} / {} | {} | {} / {} |",
            k.name(),
            v.count,
            if v.not_injected > 0 {
                format!(" ({} not injected)", v.not_injected)
            } else {
                String::new()
            },
            v.episodes,
            f(v.detection_ticks.p50),
            f(v.detection_ticks.p99),
            f(v.detection_ticks.max),
            f(v.recovery_s.p50),
            f(v.recovery_s.p99),
            f(v.recovery_s.max),
            f(v.first_return_s.p99),
            v.not_recovered,
            v.recovery_cut_by_next_episode
        );
    }
    let _ = writeln!(
        s,
        "\nRecovery: from the plant's exit from the safe state to the error back inside its pre-fault band and staying there for a second (first return: the first tick back inside it); not recovered: not so within 30 s; cut short: the next episode came first."
    );
    let _ = writeln!(
        s,
        "\nInvariants: invalid commands applied {}, unaccounted ticks {} (besides {} the logger said it lost, {} of them outside any fault), crashes of unfaulted services {}, episodes no fault explains {}; growth over the run (worst service): descriptors {:+}, RSS {:+} kB, shared-memory entries {:+}.",
        r.invalid_commands_applied,
        r.unaccounted_ticks,
        r.logger_lost_ticks,
        r.logger_lost_outside_faults,
        r.unfaulted_crashes,
        r.unexplained_episodes,
        r.leaks.fds,
        r.leaks.rss_kb,
        r.leaks.shm_entries
    );
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    fn clean() -> SoakReport {
        SoakReport {
            duration_s: 60.0,
            seed: 1,
            rate_per_min: 2.0,
            faults: BTreeMap::new(),
            invalid_commands_applied: 0,
            unaccounted_ticks: 0,
            logger_lost_ticks: 0,
            logger_lost_outside_faults: 0,
            unfaulted_crashes: 0,
            leaks: sample::Growth::default(),
            unexplained_episodes: 3,
            worst_command_loss_detection: Some(3.0),
            cycles: 60_000,
            restarts: BTreeMap::new(),
            run_dir: PathBuf::from("runs/x"),
        }
    }

    fn episode(cause: SafeCause, last_valid_tick: u64, exit_tick: u64) -> EpisodeReport {
        EpisodeReport {
            cause,
            entry_tick: last_valid_tick + 3,
            last_valid_tick,
            detection_ticks: 3,
            exit_tick: Some(exit_tick),
            band_rad: 0.03,
            band_from_tick: 0,
            worst_error_rad: 0.1,
            recovery_s: None,
            settled_s: None,
            settling_cut_by_next_episode: false,
        }
    }

    #[test]
    fn a_plant_restart_from_an_older_checkpoint_is_the_kill_s_episode() {
        // Killed at tick 10 500, resumed from the checkpoint of tick 10 000 at 10 700.
        let restart = episode(SafeCause::Restart, 10_000, 10_700);
        assert!(explains(&restart, 10_500, 10_900));
        // An episode of missed commands that began before the fault is not its doing.
        assert!(!explains(
            &episode(SafeCause::Commands, 10_000, 10_700),
            10_500,
            10_900
        ));
        assert!(explains(
            &episode(SafeCause::Commands, 10_502, 10_600),
            10_500,
            10_900
        ));
        // Nor is a restart that was over before the fault, or one that began after its window.
        assert!(!explains(
            &episode(SafeCause::Restart, 9_000, 9_400),
            10_500,
            10_900
        ));
        assert!(!explains(&restart, 9_000, 9_900));
    }

    #[test]
    fn a_missing_row_is_accounted_by_a_fault_or_the_logger_s_own_range_or_not_at_all() {
        // Rows 0..100 except 10-12 (inside a fault), 40-44 (the logger's range, no fault) and
        // 70 (nobody's).
        let seqs: Vec<u64> = (0..100)
            .filter(|k| !(10..=12).contains(k) && !(40..=44).contains(k) && *k != 70)
            .collect();
        let a = accounting(&seqs, &[(8, 15)], &[(11, 12), (40, 44)]);
        assert_eq!(a.unaccounted, 1, "tick 70");
        assert_eq!(a.lost_outside_faults, 5, "40-44; 11-12 were the fault's");
    }

    #[test]
    fn a_clean_run_keeps_every_promise() {
        assert!(violations(&clean(), 3).is_empty());
    }

    #[test]
    fn each_broken_promise_is_named() {
        let mut r = clean();
        r.invalid_commands_applied = 1;
        r.unaccounted_ticks = 7;
        r.unfaulted_crashes = 2;
        r.worst_command_loss_detection = Some(4.0);
        r.leaks.fds = 3;
        r.leaks.shm_entries = 1;
        let v = violations(&r, 3);
        assert_eq!(v.len(), 5, "{v:?}");
        assert!(v[0].contains("invalid commands applied 1"));
        assert!(v[3].contains("4 ticks"));
        assert!(v[4].contains("descriptors grew by 3"));
    }
}
