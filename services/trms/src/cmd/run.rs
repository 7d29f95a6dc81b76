//! `trms run`: the control loop as four processes over iceoryx2 shared memory.
//!
//! Starts the logger, controller and observer, then the plant (which waits until the loop is
//! wired), waits for the run to end, stops whatever is left, gathers the services' summaries
//! and writes the plots. Every run gets its own iceoryx2 prefix and instance name, so runs
//! (and tests) can go side by side; what dead processes left in shared memory is cleaned up.

use super::sim::simulate_rows_to_plots;
use anyhow::{bail, Context};
use clap::Args;
use serde_json::{json, Value};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};
use trms_core::control::LawKind;
use trms_core::scenario::{Scenario, ScenarioName};
use trms_core::sim::TrajectoryRow;
use trms_ipc::stack::{Mode, StackConfig};

#[derive(Args)]
pub struct RunArgs {
    #[arg(long, help = trms_core::scenario::SCENARIO_HELP)]
    scenario: String,
    /// Control law: smdo-smc, pid or smc.
    #[arg(long, default_value = "smdo-smc")]
    controller: String,
    /// realtime (ticks at the configured rate) or lockstep (as fast as the loop goes).
    #[arg(long)]
    mode: Option<String>,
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

/// Children killed on drop, and the run's shared memory removed after them, so an error (or
/// a failing test) never leaves processes or resources behind.
struct Children(Vec<(&'static str, Child)>, Option<iceoryx2::config::Config>);

impl Drop for Children {
    fn drop(&mut self) {
        for (_, c) in &mut self.0 {
            let _ = c.kill();
            let _ = c.wait();
        }
        if let Some(ice) = &self.1 {
            let _ = trms_ipc::ports::cleanup(ice, Duration::from_millis(500));
            trms_ipc::ports::remove_run_leftovers(ice);
        }
    }
}

/// `pids.json` of the run directory: how `trms inject` finds the services.
fn write_pids(out: &Path, kids: &Children) -> anyhow::Result<()> {
    let m: serde_json::Map<String, Value> = kids
        .0
        .iter()
        .map(|(n, c)| (n.to_string(), json!(c.id())))
        .collect();
    std::fs::write(
        out.join("pids.json"),
        serde_json::to_string_pretty(&m)? + "\n",
    )?;
    Ok(())
}

fn service_bin(name: &str) -> anyhow::Result<PathBuf> {
    let exe = std::env::current_exe().context("own executable path")?;
    let p = exe.parent().context("executable directory")?.join(name);
    if !p.exists() {
        bail!("{} not found next to trms: build the workspace (cargo build --release --workspace --bins)", p.display());
    }
    Ok(p)
}

fn read_json(p: &Path) -> anyhow::Result<Value> {
    let text = std::fs::read_to_string(p)
        .with_context(|| format!("{} missing: did the service fail?", p.display()))?;
    serde_json::from_str(&text).with_context(|| format!("{} is not JSON", p.display()))
}

pub fn run(a: RunArgs) -> anyhow::Result<()> {
    let name: ScenarioName = a.scenario.parse().map_err(anyhow::Error::msg)?;
    let law: LawKind = a.controller.parse().map_err(anyhow::Error::msg)?;
    let mut cfg = match &a.config {
        Some(p) => {
            let text = std::fs::read_to_string(p)
                .with_context(|| format!("cannot read config {}", p.display()))?;
            StackConfig::from_toml_str(&text)
                .with_context(|| format!("bad config {}", p.display()))?
        }
        None => StackConfig::from_toml_str("")?,
    };
    if let Some(m) = &a.mode {
        cfg.stack.mode = match m.as_str() {
            "realtime" => Mode::Realtime,
            "lockstep" => Mode::Lockstep,
            _ => bail!("unknown mode `{m}` (expected realtime or lockstep)"),
        };
    }
    if let Some(d) = a.duration {
        if !(d.is_finite() && d > 0.0) {
            bail!("duration must be positive and finite, got {d}");
        }
    }
    let pid = std::process::id();
    let mode = if cfg.stack.mode == Mode::Lockstep {
        "lockstep"
    } else {
        "realtime"
    };
    let out = a
        .out
        .clone()
        .unwrap_or_else(|| PathBuf::from(format!("runs/{}-{mode}-{pid}", name.name())));
    std::fs::create_dir_all(&out).with_context(|| format!("cannot create {}", out.display()))?;
    let out = out.canonicalize()?;
    cfg.stack.instance = format!("run{pid}");
    cfg.stack.iceoryx_prefix = format!("trms{pid}_");
    cfg.stack.log_dir = out.to_string_lossy().into_owned();
    cfg.validate()?;
    let cfg_path = out.join("stack.toml");
    std::fs::write(&cfg_path, cfg.to_toml_string())?;
    let c = cfg_path.to_string_lossy().into_owned();
    let sc = Scenario::new(name, &cfg.core.model()?);
    let duration = a.duration.unwrap_or(sc.duration_s);
    let dur = format!("{duration}");

    let spawn = |bin: &str, extra: &[&str]| -> anyhow::Result<Child> {
        Command::new(service_bin(bin)?)
            .args(["--config", &c])
            .args(extra)
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .spawn()
            .with_context(|| format!("cannot start {bin}"))
    };
    // Service table: name, binary, arguments. The plant is last: it starts the clock.
    let specs: Vec<(&'static str, &'static str, Vec<String>)> = vec![
        ("logger", "trms-logger", vec![]),
        (
            "controller",
            "trms-controller",
            vec![
                "--scenario".into(),
                name.name().into(),
                "--controller".into(),
                law.name().into(),
            ],
        ),
        ("observer", "trms-observer", vec![]),
        (
            "plant",
            "trms-plant",
            vec![
                "--scenario".into(),
                name.name().into(),
                "--duration".into(),
                dur.clone(),
            ],
        ),
    ];
    let mut kids = Children(Vec::new(), cfg.iceoryx().ok());
    for (svc, bin, args) in &specs {
        let args: Vec<&str> = args.iter().map(String::as_str).collect();
        kids.0.push((svc, spawn(bin, &args)?));
    }
    write_pids(&out, &kids)?;
    let bar = indicatif::ProgressBar::new_spinner();
    bar.set_message(format!(
        "{} / {} ({mode}, {duration} s simulated)",
        name.name(),
        law.name()
    ));
    let start = Instant::now();
    let limit = Duration::from_secs_f64(
        duration
            * if cfg.stack.mode == Mode::Lockstep {
                1.0
            } else {
                2.0
            }
            + 30.0,
    );
    // Supervise: a service that dies is restarted by the policy of `[stack.supervision]`
    // (the same limits the systemd units apply). A restarted plant resumes the run from its
    // checkpoint (realtime mode); the plant's clean exit ends the run.
    let sup = cfg.stack.supervision;
    let mut recent: std::collections::BTreeMap<&str, Vec<Instant>> = Default::default();
    let mut restarts: std::collections::BTreeMap<&str, usize> = Default::default();
    let mut events = Vec::new();
    let plant_idx = kids.0.len() - 1;
    let mut codes: Vec<(&str, Option<i32>)> = Vec::new();
    let mut finished = vec![false; plant_idx];
    'run: loop {
        if start.elapsed() > limit {
            bail!("the run did not finish within {limit:?}; all services stopped");
        }
        for i in 0..kids.0.len() {
            let svc = kids.0[i].0;
            if i < plant_idx && finished[i] {
                continue;
            }
            let Some(st) = kids.0[i].1.try_wait()? else {
                continue;
            };
            if st.success() || (i == plant_idx && cfg.stack.mode == Mode::Lockstep) {
                // A clean exit: the plant ended the run, or a stage saw its end-of-run marker.
                // (A lockstep plant that dies ends the run too: it has no clock to resume on.)
                codes.push((svc, st.code()));
                if i == plant_idx {
                    break 'run;
                }
                finished[i] = true;
                continue;
            }
            let times = recent.entry(svc).or_default();
            times.retain(|t| t.elapsed() < Duration::from_secs(sup.window_s));
            if times.len() as u32 >= sup.max_restarts {
                bail!(
                    "{svc} died ({st}) and exceeded {} restarts in {} s; all services stopped",
                    sup.max_restarts,
                    sup.window_s
                );
            }
            std::thread::sleep(Duration::from_millis(sup.backoff_ms));
            let (_, bin, args) = &specs[i];
            let args: Vec<&str> = args.iter().map(String::as_str).collect();
            kids.0[i].1 = spawn(bin, &args)?;
            times.push(Instant::now());
            *restarts.entry(svc).or_default() += 1;
            events.push(json!({"service": svc, "exit": st.to_string(), "at_s": start.elapsed().as_secs_f64()}));
            bar.println(format!("restarted {svc} ({st})"));
            write_pids(&out, &kids)?;
        }
        bar.tick();
        std::thread::sleep(Duration::from_millis(10));
    }
    // The others stop at the plant's end-of-run marker; give them a moment, then stop them.
    let grace = Instant::now();
    for (i, (svc, child)) in kids.0[..plant_idx].iter_mut().enumerate() {
        if finished[i] {
            continue;
        }
        loop {
            if let Some(st) = child.try_wait()? {
                codes.push((*svc, st.code()));
                break;
            }
            if grace.elapsed() > Duration::from_secs(10) {
                bail!("{svc} did not stop after the end of the run");
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    }
    bar.finish_and_clear();
    kids.0.clear();
    if let Ok(ice) = cfg.iceoryx() {
        let _ = trms_ipc::ports::cleanup(&ice, Duration::from_millis(500));
        trms_ipc::ports::remove_run_leftovers(&ice);
    }
    for (svc, code) in &codes {
        if *code != Some(0) {
            bail!("{svc} exited with {code:?}; see {}", out.display());
        }
    }
    let plant = read_json(&out.join("plant.json"))?;
    let obs = read_json(&out.join("observer.json"))?;
    let ctl = read_json(&out.join("controller.json"))?;
    // The logger writes trajectory.csv, and after each restart a new segment
    // (trajectory.1.csv, ...); a killed logger leaves its trajectory without a summary. The
    // run's rows are all segments' rows, in seq order; every other tick counts as missed.
    let mut rows: Vec<TrajectoryRow> = Vec::new();
    let mut segments = 0;
    let mut log = Value::Null;
    for n in 0.. {
        let suffix = if n == 0 {
            String::new()
        } else {
            format!(".{n}")
        };
        let traj = out.join(format!("trajectory{suffix}.csv"));
        if !traj.exists() {
            break;
        }
        segments += 1;
        // A killed logger may leave its last row cut short, possibly right after a comma (then
        // it even has all its fields): only newline-terminated rows count.
        let text = std::fs::read(&traj)?;
        let whole = text.iter().rposition(|b| *b == b'\n').map_or(0, |i| i + 1);
        let mut rd = csv::Reader::from_reader(&text[..whole]);
        for r in rd.deserialize() {
            match r {
                Ok(r) => rows.push(r),
                Err(_) => break, // damaged: nothing after it is trusted
            }
        }
        if let Ok(v) = read_json(&out.join(format!("logger{suffix}.json"))) {
            log = v;
        }
    }
    rows.sort_by_key(|r| r.seq);
    let rows_total = rows.len() as u64;
    let indices = {
        let c = &cfg.core;
        let dt = c.loop_.dt();
        let every = (c.indices.sample_period_s / dt).round() as u64;
        let mut acc = trms_core::indices::IndexAccumulator::new(
            dt,
            every,
            c.indices.settle_window_s,
            c.actuator.duty_min,
            c.actuator.duty_max,
        );
        for r in &rows {
            acc.push(
                r.seq,
                trms_core::Axes::new(r.ref_raw_h, r.ref_raw_v),
                trms_core::Axes::new(r.a_h_true, r.a_v_true),
                trms_core::Axes::new(r.u_h, r.u_v),
            );
        }
        serde_json::to_value(acc.finish())?
    };
    let report = fault_report(&plant, &rows, cfg.core.loop_.dt());
    std::fs::write(out.join("faults.md"), &report.markdown)?;
    // A plot that cannot be drawn costs the plot, not the run's report.
    if !report.curves.is_empty() {
        if let Err(e) = crate::plot::recoveries(
            &out.join("faults.png"),
            &format!("{}: recovery after each safe-state episode", name.name()),
            &report.curves,
        ) {
            eprintln!("warning: {e:#}");
        }
    }
    let lat = |v: &Value| json!({"p50": v["p50"], "p99": v["p99"], "p999": v["p999"], "max": v["max"], "count": v["count"], "deadline_misses": v["deadline_misses"]});
    let summary = json!({
        "scenario": name.name(),
        "controller": law.name(),
        "mode": mode,
        "cycles": plant["ticks"],
        "cycles_per_s": plant["ticks"].as_f64().unwrap_or(0.0) / plant["loop_s"].as_f64().unwrap_or(f64::NAN),
        "deadline_misses": plant["e2e_us"]["deadline_misses"],
        "error_index": indices["error_index"],
        "control_index": indices["control_index"],
        "chattering": indices["chattering"],
        "latency_us": {
            "e2e": lat(&plant["e2e_us"]),
            "wake": lat(&plant["wake_late_us"]),
            "observer_compute": lat(&obs["observer_compute_us"]),
            "levant_compute": lat(&obs["levant_compute_us"]),
            "controller_compute": lat(&ctl["controller_compute_us"]),
            "hop_plant_observer": lat(&obs["hop_us"]),
            "hop_observer_controller": lat(&ctl["hop_us"]),
        },
        "plant": {"missing_commands": plant["missing_commands"], "first_missing_seq": plant["first_missing_seq"], "stale_commands": plant["stale_commands"],
                  "invalid_commands": plant["invalid_commands"], "safe_state_entries": plant["safe_state_entries"]},
        "logger": {"received": rows_total, "missed": plant["ticks"].as_u64().unwrap_or(0).saturating_sub(rows_total), "segments": segments,
                   "measurement": log["measurement"], "estimate": log["estimate"], "command": log["command"],
                   "rows_unwritten": log["rows_unwritten"], "binlog_unwritten": log["binlog_unwritten"]},
        "faults": {
            "safe_state_entries": plant["safe_state_entries"],
            "max_detection_ticks": plant["max_detection_ticks"],
            "invalid_commands_rejected": plant["invalid_commands"],
            "stale_commands_rejected": plant["stale_commands"],
            "invalid_commands_applied": plant["invalid_commands_applied"],
            "io_read_failures": plant["io_read_failures"],
            "io_write_failures": plant["io_write_failures"],
            "restarts": {
                "plant": restarts.get("plant").copied().unwrap_or(0),
                "observer": restarts.get("observer").copied().unwrap_or(0),
                "controller": restarts.get("controller").copied().unwrap_or(0),
                "logger": restarts.get("logger").copied().unwrap_or(0),
            },
            "plant_resumes": plant["resumes"],
            "events": events,
            "episodes": report.episodes,
            "detection_ticks": report.detection,
            "recovery_s": report.recovery,
            "per_episode": report.per_episode,
        },
        "wall_s": start.elapsed().as_secs_f64(),
        "run_dir": out,
    });
    std::fs::write(
        out.join("summary.json"),
        serde_json::to_string_pretty(&summary)? + "\n",
    )?;
    simulate_rows_to_plots(
        &out,
        &format!("{} / {} ({mode})", name.name(), law.name()),
        &rows,
    )?;
    let hists: Vec<crate::plot::Curve> = [
        "e2e",
        "wake",
        "hop-plant-observer",
        "hop-observer-controller",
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
    .collect();
    crate::plot::latency(
        &out.join("latency.png"),
        &format!("{} ({mode}): latency percentiles", name.name()),
        &hists,
    )?;
    if a.json {
        println!("{}", serde_json::to_string_pretty(&summary)?);
    } else {
        let l = &summary["latency_us"];
        println!(
            "{} / {} ({mode}): {} cycles in {:.1} s wall",
            name.name(),
            law.name(),
            summary["cycles"],
            start.elapsed().as_secs_f64()
        );
        println!(
            "  error index h {:.2} v {:.2}",
            summary["error_index"]["h"].as_f64().unwrap_or(f64::NAN),
            summary["error_index"]["v"].as_f64().unwrap_or(f64::NAN)
        );
        for k in [
            "e2e",
            "wake",
            "observer_compute",
            "levant_compute",
            "controller_compute",
        ] {
            println!(
                "  {k:<20} p50 {:>8.1} us  p99 {:>8.1} us  max {:>9.1} us",
                l[k]["p50"].as_f64().unwrap_or(0.0),
                l[k]["p99"].as_f64().unwrap_or(0.0),
                l[k]["max"].as_f64().unwrap_or(0.0)
            );
        }
        println!(
            "  deadline misses {}, logger missed {}",
            summary["deadline_misses"], summary["logger"]["missed"]
        );
        println!("  wrote {}", out.display());
    }
    Ok(())
}

struct FaultReport {
    markdown: String,
    episodes: usize,
    detection: Value,
    recovery: Value,
    /// Per episode: the last valid tick before it and the recovery time (null: none within 30 s).
    per_episode: Vec<Value>,
    /// Error minus band around the deepest episodes (the fault report's plot), time since exit.
    curves: Vec<crate::plot::Curve>,
}

/// How far back the pre-fault band looks. The loop's slowest mode near hover is a pitch swing
/// of ~2.3 s period (measured on `stabilize`, 5-15 s); a shorter window taken in its trough
/// gives a band the fault-free loop itself leaves (a 1 s window did, and reported 1.19 s of
/// "recovery" that was the swing).
const BAND_WINDOW_S: f64 = 3.0;

/// Per safe-state episode: how fast it was detected, how long it lasted, and how long the
/// loop took after it to bring the error back inside the band it held before the fault
/// (its largest error over [`BAND_WINDOW_S`], never reaching back into the previous
/// episode, plus 0.02 rad; an episode less than a second after the previous one keeps that
/// one's band).
fn fault_report(plant: &Value, rows: &[TrajectoryRow], dt: f64) -> FaultReport {
    let eps = plant["episodes"].as_array().cloned().unwrap_or_default();
    let at = |k: u64| {
        rows.binary_search_by_key(&k, |r| r.seq)
            .ok()
            .map(|i| &rows[i])
    };
    // The true angles where the plant knows them (simulator), the measured ones on a rig.
    let err = |r: &TrajectoryRow| {
        let (h, v) = if r.a_h_true.is_finite() && r.a_v_true.is_finite() {
            (r.a_h_true, r.a_v_true)
        } else {
            (r.a_h, r.a_v)
        };
        (r.ref_raw_h - h).abs().max((r.ref_raw_v - v).abs())
    };
    let ticks_per_s = (1.0 / dt).round() as u64;
    let window = (BAND_WINDOW_S / dt).round() as u64;
    let mut md = String::from("# Fault report\n\n| # | cause | last valid tick | detection [ticks] | safe state [ticks] | band [rad] | worst after [rad] | recovery [s] | settled [s] |\n|---|---|---|---|---|---|---|---|---|\n");
    // Where the previous episode ended (its exit, or its entry if it never ended).
    let (mut prev_end, mut prev_band) = (0u64, 0.0f64);
    let (mut det, mut rec): (Vec<u64>, Vec<f64>) = (Vec::new(), Vec::new());
    let mut unrecovered = 0;
    let (mut settle, mut unsettled, mut interrupted) = (Vec::new(), 0, 0);
    // (how far past its band the episode went, its curve) for the plot.
    let mut curves: Vec<(f64, crate::plot::Curve)> = Vec::new();
    let mut per_episode = Vec::new();
    for (n, e) in eps.iter().enumerate() {
        let last = e["last_valid_tick"].as_u64().unwrap_or(0);
        let d = e["detection_ticks"].as_u64().unwrap_or(0);
        det.push(d);
        let exit = e["exit_tick"].as_u64();
        let from = last.saturating_sub(window).max(prev_end).min(last);
        let own = (from..last).filter_map(at).map(err).fold(0.0, f64::max) + 0.02;
        // Less than a second since the previous episode: the loop was still recovering from
        // it, so this one is judged against the band that one was.
        let band = if n > 0 && last - from < ticks_per_s {
            prev_band
        } else {
            own
        };
        prev_band = band;
        prev_end = exit.unwrap_or(e["entry_tick"].as_u64().unwrap_or(last));
        let recovery = exit.and_then(|x| {
            (x..x + 30 * ticks_per_s)
                .find(|k| at(*k).is_some_and(|r| err(r) <= band))
                .map(|k| (k - x) as f64 * dt)
        });
        // Back and staying back: the first tick from which the error stays inside the band
        // for a second (or until the next episode, or the end of the log).
        let hold_end = eps
            .get(n + 1)
            .and_then(|e| e["last_valid_tick"].as_u64())
            .unwrap_or(u64::MAX)
            .min(rows.last().map_or(0, |r| r.seq + 1));
        let settled = exit.and_then(|x| {
            let limit = (x + 30 * ticks_per_s).min(hold_end);
            let mut streak = x;
            for k in x..limit {
                if at(k).is_some_and(|r| err(r) > band) {
                    streak = k + 1;
                } else if k + 1 - streak >= ticks_per_s {
                    return Some((streak - x) as f64 * dt);
                }
            }
            // The next episode (or the log's end) came first: inside the band until then.
            (limit == hold_end && streak < limit).then(|| (streak - x) as f64 * dt)
        });
        // Not settled because the next episode came first (a VM stall right after a restart)
        // is not the same finding as not settled within 30 s.
        let cut = settled.is_none() && exit.is_some_and(|x| hold_end < x + 30 * ticks_per_s);
        match settled {
            Some(s) => settle.push(s),
            None if cut => interrupted += 1,
            None => unsettled += 1,
        }
        // The largest error from the fault to one second after the exit: how far it went.
        let worst = (last..exit.map_or(last, |x| x + ticks_per_s))
            .filter_map(at)
            .map(err)
            .fold(0.0, f64::max);
        match recovery {
            Some(r) => rec.push(r),
            None => unrecovered += 1,
        }
        if let Some(x) = exit {
            // To 3 s after the exit, every 10th tick (the outage itself has no complete rows).
            let pts = (last..x + 3 * ticks_per_s)
                .step_by(10)
                .filter_map(|k| at(k).map(|r| ((k as f64 - x as f64) * dt, err(r) - band)))
                .collect();
            let cause = match e["cause"].as_str() {
                Some("commands") | None => String::new(),
                Some(c) => format!(" {c}"),
            };
            let name = format!("#{} at {:.1} s{cause}", n + 1, last as f64 * dt);
            curves.push((worst - band, (name, pts)));
        }
        per_episode.push(json!({"cause": e["cause"], "entry_tick": e["entry_tick"], "last_valid_tick": last, "detection_ticks": d, "exit_tick": exit, "band_rad": band, "band_from_tick": from, "worst_error_rad": worst, "recovery_s": recovery, "settled_s": settled, "settling_cut_by_next_episode": cut}));
        let safe = exit.map_or("to the end".to_string(), |x| {
            (x - e["entry_tick"].as_u64().unwrap_or(x)).to_string()
        });
        let secs = |v: Option<f64>| v.map_or("not within 30 s".to_string(), |r| format!("{r:.3}"));
        let r = secs(recovery);
        let st = if cut {
            "next episode first".to_string()
        } else {
            secs(settled)
        };
        let cause = e["cause"].as_str().unwrap_or("commands");
        md += &format!(
            "| {} | {cause} | {last} | {d} | {safe} | {band:.3} | {worst:.3} | {r} | {st} |\n",
            n + 1
        );
    }
    det.sort_unstable();
    rec.sort_by(f64::total_cmp);
    settle.sort_by(f64::total_cmp);
    let pct = |v: &[f64], p: f64| {
        if v.is_empty() {
            f64::NAN
        } else {
            v[((v.len() - 1) as f64 * p).round() as usize]
        }
    };
    let detf: Vec<f64> = det.iter().map(|d| *d as f64).collect();
    md += &format!("\nDetection: p50 {} ticks, max {} ticks. Recovery (first back in the band): p50 {:.3} s, max {:.3} s, {} episode(s) not recovered. Settled (back and staying for 1 s): p50 {:.3} s, max {:.3} s, {} not settled within 30 s, {} cut short by the next episode.\n", pct(&detf, 0.5), pct(&detf, 1.0), pct(&rec, 0.5), pct(&rec, 1.0), unrecovered, pct(&settle, 0.5), pct(&settle, 1.0), unsettled, interrupted);
    curves.sort_by(|a, b| b.0.total_cmp(&a.0));
    let shown = curves.len().min(crate::plot::RECOVERY_CURVES);
    if shown > 0 {
        md += &format!(
            "\n![recoveries](faults.png)\n\nThe plot: error minus band around the {shown} deepest of {} episodes (below zero: inside the band).\n",
            curves.len()
        );
    }
    FaultReport {
        curves: curves.into_iter().take(shown).map(|(_, c)| c).collect(),
        markdown: md,
        episodes: eps.len(),
        detection: json!({"p50": pct(&detf, 0.5), "max": pct(&detf, 1.0)}),
        recovery: json!({"p50": pct(&rec, 0.5), "max": pct(&rec, 1.0), "unrecovered": unrecovered,
            "settled_p50": pct(&settle, 0.5), "settled_max": pct(&settle, 1.0), "unsettled": unsettled,
            "settling_cut_by_next_episode": interrupted}),
        per_episode,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A 1 kHz log with pitch error `e(k)` on every tick (yaw on target).
    fn rows(n: u64, e: impl Fn(u64) -> f64) -> Vec<TrajectoryRow> {
        let header = "t,seq,ref_raw_h,ref_raw_v,ref_h,ref_v,a_h,a_v,a_h_true,a_v_true,omega_h_true,omega_v_true,omega_h_est,omega_v_est,u_hh_est,u_vv_est,dist_h,dist_v,delta1_h,delta1_v,U_h,U_v,cmd_h,cmd_v";
        let zeros = vec!["0"; 24].join(",");
        let text = format!("{header}\n{zeros}\n");
        let mut r = csv::Reader::from_reader(text.as_bytes());
        let base: TrajectoryRow = r.deserialize().next().unwrap().unwrap();
        (0..n)
            .map(|k| TrajectoryRow {
                seq: k,
                t: k as f64 * 1e-3,
                a_v: e(k),
                a_v_true: e(k),
                ..base
            })
            .collect()
    }

    fn plant(eps: &[(u64, u64)]) -> Value {
        let eps: Vec<Value> = eps
            .iter()
            .map(|&(last, exit)| json!({"last_valid_tick": last, "entry_tick": last + 3, "detection_ticks": 3, "exit_tick": exit, "cause": "commands"}))
            .collect();
        json!({ "episodes": eps })
    }

    /// A slow swing the fault-free loop makes (error 0-0.08 rad, 2.3 s period): a kill just
    /// after its trough has nothing to recover from, but the error rises to the peak within
    /// the next second. A band over the last second alone (0.073 rad here) would call that
    /// rise an unsettled recovery.
    #[test]
    fn the_band_spans_the_slow_swing() {
        let swing = |k: u64| 0.04 * (1.0 + (2.0 * std::f64::consts::PI * k as f64 / 2300.0).sin());
        let log = rows(20_000, swing);
        let trough = 1725 + 4 * 2300;
        let rep = fault_report(&plant(&[(trough + 300, trough + 350)]), &log, 1e-3);
        let e = &rep.per_episode[0];
        assert!((e["band_rad"].as_f64().unwrap() - 0.10).abs() < 1e-3, "{e}");
        assert_eq!(e["recovery_s"].as_f64(), Some(0.0), "{e}");
        assert_eq!(e["settled_s"].as_f64(), Some(0.0), "{e}");
    }

    #[test]
    fn recovery_is_first_return_and_settling_is_staying() {
        // Steady 0.01 rad; after the fault 0.2 rad until 1.5 s past the exit, then back, with
        // one excursion at +0.3 s in between that already re-enters the band.
        let exit = 8_000;
        let log = rows(20_000, |k| {
            if (exit..exit + 1500).contains(&k) && k != exit + 300 {
                0.2
            } else {
                0.01
            }
        });
        let rep = fault_report(&plant(&[(7_900, exit)]), &log, 1e-3);
        let e = &rep.per_episode[0];
        assert!((e["band_rad"].as_f64().unwrap() - 0.03).abs() < 1e-9, "{e}");
        assert!(
            (e["recovery_s"].as_f64().unwrap() - 0.3).abs() < 1e-9,
            "{e}"
        );
        assert!((e["settled_s"].as_f64().unwrap() - 1.5).abs() < 1e-9, "{e}");
        assert!(
            (e["worst_error_rad"].as_f64().unwrap() - 0.2).abs() < 1e-9,
            "{e}"
        );
    }

    #[test]
    fn the_next_episode_cuts_settling_short_and_inherits_the_band() {
        let log = rows(20_000, |k| {
            if (8_000..8_400).contains(&k) {
                0.2
            } else {
                0.01
            }
        });
        // The second episode starts 200 ticks after the first one's exit, inside its sag.
        let rep = fault_report(&plant(&[(7_900, 8_000), (8_200, 8_250)]), &log, 1e-3);
        let (a, b) = (&rep.per_episode[0], &rep.per_episode[1]);
        assert_eq!(a["settled_s"], Value::Null, "{a}");
        assert_eq!(a["settling_cut_by_next_episode"], true, "{a}");
        // Its own window (8000..8200) is all sag; it keeps the first one's band instead.
        assert_eq!(b["band_rad"], a["band_rad"], "{b}");
        assert!(
            (b["settled_s"].as_f64().unwrap() - 0.15).abs() < 1e-9,
            "{b}"
        );
        assert!(rep.markdown.contains("next episode first"));
    }

    #[test]
    fn measured_angles_stand_in_for_truth_on_a_rig() {
        let mut log = rows(12_000, |k| {
            if (8_000..8_500).contains(&k) {
                0.2
            } else {
                0.01
            }
        });
        for r in &mut log {
            (r.a_h_true, r.a_v_true) = (f64::NAN, f64::NAN);
        }
        let rep = fault_report(&plant(&[(7_900, 8_000)]), &log, 1e-3);
        let e = &rep.per_episode[0];
        assert!(
            (e["recovery_s"].as_f64().unwrap() - 0.5).abs() < 1e-9,
            "{e}"
        );
    }
}
