//! trms-plant: the clock master and the hardware boundary.
//!
//! Each tick k (at t0 + k T in realtime mode, as soon as command k-1 arrived in lockstep
//! mode) it applies command k-1 — only if it is present, fresh (seq k-1) and valid; else it
//! holds the last applied duty, and after `max_missed_commands` consecutive misses goes to
//! its safe state (rotors off) — samples the plant, and publishes Measurement k. The
//! simulated rig is the backend here; a hardware backend replaces `Plant` + `Sensor`.
//!
//! Restarted after a crash (SIGKILL, a fault), it resumes the run from its checkpoint
//! (see [`checkpoint`]) instead of starting the scenario again.
//!
//! Exit codes: 0 run complete or stopped by SIGINT/SIGTERM (rotors commanded to zero first),
//! 2 bad configuration, 3 iceoryx2 failure.

mod checkpoint;
mod rig;

use checkpoint::{Counters, Resumed};
use clap::Parser;
use iceoryx2::prelude::PortFactory;
use rig::{Rig, RigError, SimRig};
use serde::Serialize;
use std::path::PathBuf;
use std::time::Duration;
use trms_core::plant::{Plant, Sensor};
use trms_core::Axes;
use trms_ipc::cli::{exit, fail, load, stop_flag, stopped, write_report};
use trms_ipc::ports::{node, open, send, Topic};
use trms_ipc::samples::{CommandV1, MeasurementV1, Stamp, END_OF_RUN};
use trms_ipc::stack::Mode;
use trms_ipc::timing::{now_ns, sleep_until, Latency, LatencySummary};

#[derive(Parser)]
struct Args {
    /// The stack's configuration (TOML: `trms config --stack` prints every key).
    #[arg(long)]
    config: PathBuf,
    #[arg(long, help = trms_core::scenario::SCENARIO_HELP)]
    scenario: String,
    /// Simulated time, s (default: the scenario's).
    #[arg(long)]
    duration: Option<f64>,
}

/// One stay in the safe state.
#[derive(Serialize, Clone, Copy)]
struct Episode {
    /// Tick of the last valid command before the outage, and of the safe-state entry.
    last_valid_tick: u64,
    entry_tick: u64,
    detection_ticks: u32,
    /// First tick with a fresh valid command again (None: the run ended in the safe state).
    exit_tick: Option<u64>,
    /// What put the plant there: missing commands, or a failed sensor read / actuator write.
    cause: &'static str,
}

#[derive(Serialize)]
struct Summary {
    service: &'static str,
    mode: Mode,
    ticks: u64,
    /// Duration of the tick loop, s (throughput = ticks / loop_s).
    loop_s: f64,
    applied: u64,
    missing_commands: u64,
    /// Seq of the first command that did not arrive in time (None: every command did).
    first_missing_seq: Option<u64>,
    stale_commands: u64,
    invalid_commands: u64,
    safe_state_entries: u64,
    max_detection_ticks: u32,
    episodes: Vec<Episode>,
    invalid_commands_applied: u64,
    wake_late_us: LatencySummary,
    e2e_us: LatencySummary,
    rt: trms_ipc::rt::RtReport,
    /// Restarts of the plant during this run, oldest first (the counters above include the
    /// ticks of the earlier processes up to their last checkpoint).
    resumes: Vec<Resumed>,
    /// Ticks whose sensor read or actuator write failed (each puts the plant in its safe state).
    io_read_failures: u64,
    io_write_failures: u64,
}

/// Moves `from` toward `to` by at most `step` per axis.
/// The true state of a rig that does not know it (hardware): NaN, as the samples document.
fn nan_state() -> trms_core::model::RateState {
    let n = Axes::splat(f64::NAN);
    trms_core::model::RateState {
        angle: n,
        rate: n,
        rotor: n,
    }
}

fn slew(from: Axes<f64>, to: Axes<f64>, step: f64) -> Axes<f64> {
    from.zip(to, |a, b| a + (b - a).clamp(-step, step))
}

fn main() {
    // The ports and the node drop at the end of `run`, which removes their shared memory.
    std::process::exit(run());
}

fn run() -> i32 {
    let a = Args::parse();
    let cfg = load(&a.config).unwrap_or_else(|e| fail(exit::CONFIG, e));
    let (sc, model) = trms_ipc::cli::scenario(&cfg, &a.scenario);
    let dt = cfg.core.loop_.dt();
    let period_ns = (dt * 1e9).round() as u64;
    let last = (a.duration.unwrap_or(sc.duration_s) / dt).round() as u64;
    let ice = cfg.iceoryx().unwrap_or_else(|e| fail(exit::CONFIG, e));
    let node = node(&ice, "plant").unwrap_or_else(|e| fail(exit::IPC, e));
    let inst = &cfg.stack.instance;
    let mch = open::<MeasurementV1>(&node, inst, Topic::Measurement)
        .unwrap_or_else(|e| fail(exit::IPC, e));
    let cch = open::<CommandV1>(&node, inst, Topic::Command).unwrap_or_else(|e| fail(exit::IPC, e));
    let (mpub, mnot) = mch.publisher().unwrap_or_else(|e| fail(exit::IPC, e));
    let (csub, clis) = cch.subscriber(16).unwrap_or_else(|e| fail(exit::IPC, e));
    // Start the clock only when the loop is wired: the observer (and the logger, if
    // configured) subscribed to measurements and the controller publishing commands.
    let wired = || {
        mch.pubsub.dynamic_config().number_of_subscribers() >= cfg.stack.wait_for_subscribers
            && cch.pubsub.dynamic_config().number_of_publishers() >= 1
    };
    // Ready once the ports exist (systemd starts the other services after this), then wait
    // for them. The watchdog thread starts here, before the real-time setup below.
    let mut hb = trms_ipc::notify::Heartbeat::start();
    hb.ready("ports up, waiting for the loop to be wired");
    let give_up = now_ns() + 10_000_000_000;
    while !wired() && now_ns() < give_up {
        hb.alive();
        std::thread::sleep(Duration::from_millis(5));
    }
    if !wired() {
        eprintln!("warning: starting before the loop is wired (observer/controller missing?)");
    }
    let stop = stop_flag();
    let lockstep = cfg.stack.mode == Mode::Lockstep;
    // Resume or start: the schedule, the first tick, the state and the counters so far.
    let resume = if lockstep {
        None
    } else {
        checkpoint::load(&cfg.stack.log_dir, inst, period_ns, now_ns())
    };
    let (t0, first, x0, base, mut resumes) = match &resume {
        Some(c) => {
            // The first tick at least 50 periods from now, on the run's own schedule.
            let due = now_ns() + 50 * period_ns;
            let k1 = due
                .saturating_sub(c.t0_ns)
                .div_ceil(period_ns)
                .max(c.next_k);
            (c.t0_ns, k1, c.state(), c.counters, c.resumes.clone())
        }
        None => (
            now_ns() + 50 * period_ns,
            0,
            sc.x0,
            Counters::default(),
            Vec::new(),
        ),
    };
    if let Some(c) = &resume {
        resumes.push(Resumed {
            from_tick: c.next_k,
            at_tick: first,
        });
        eprintln!(
            "resuming at tick {first} from the checkpoint of tick {} (rotors off in between)",
            c.next_k
        );
    }
    // Before the real-time setup: the checkpoint thread stays SCHED_OTHER.
    let ckpt = (!lockstep).then(|| {
        checkpoint::Writer::start(&cfg.stack.log_dir, inst, t0, period_ns, resumes.clone())
    });
    let mut health =
        trms_ipc::ports::HealthReporter::new(&node, inst, 1).unwrap_or_else(|e| fail(exit::IPC, e));
    let rt = trms_ipc::rt::setup(cfg.stack.rt_priority, cfg.stack.cpu);

    let faults = sc.faults.overlay(&cfg.core.faults);
    let mut plant = Plant::new(
        model,
        &x0,
        faults,
        dt / f64::from(cfg.core.loop_.plant_substeps),
    );
    if let Some(c) = &resume {
        // The outage: the beam moves on with the rotors off (the drive's output watchdog).
        plant.advance(Axes::splat(0.0), (first - c.next_k) as f64 * dt);
    }
    let mut rig = SimRig::new(
        plant,
        Sensor::new(cfg.core.sensor),
        cfg.stack.io_faults.clone(),
        dt,
    );
    let (mut io_read_failures, mut io_write_failures) = (0u64, 0u64);
    // Ticks in a row with working I/O: the safe state entered for an I/O failure is left
    // only after a whole tick of successful reads and writes (and fresh commands).
    let mut io_ok_streak = 1u32;
    let mut wake = Latency::new(cfg.stack.deadlines_us.wake * 1000);
    let mut e2e = Latency::new(cfg.stack.deadlines_us.e2e * 1000);
    let (mut applied_n, mut missing, mut stale, mut invalid, mut safe_entries) = (
        base.applied,
        base.missing,
        base.stale,
        base.invalid,
        base.safe_entries,
    );
    let mut applied = Axes::splat(0.0);
    let mut consecutive_misses = 0u32;
    // Ticks from the last valid command to the safe state, worst case over the run.
    let mut max_detection = base.max_detection as u32;
    // Safe-state episodes, for the fault report (pre-allocated: nothing allocates in the loop).
    let mut episodes: Vec<Episode> = Vec::with_capacity(1024);
    let mut invalid_applied = base.invalid_applied;
    // A resumed plant starts with the rotors off, and leaves that only through the ramp.
    let mut in_safe_state = resume.is_some();
    let mut recovering = false;
    let ramp = cfg.stack.safe_ramp_per_s * dt;
    let ramp_down = cfg.stack.safe_ramp_down_per_s * dt;
    let timeout = Duration::from_millis(cfg.stack.lockstep_timeout_ms);
    let mut prev_sched = t0 + first * period_ns;
    let mut ticks = base.ticks;
    let loop_start = now_ns();
    // Command k-1 with its arrival time, collected while waiting for tick k.
    let mut pending: Option<(CommandV1, u64)> = None;
    let mut first_missing: Option<u64> = None;
    // A valid command for the wanted tick is never displaced by another (a rogue publisher's
    // bad command counts as rejected and changes nothing).
    let drain =
        |want: u64, pending: &mut Option<(CommandV1, u64)>, stale: &mut u64, invalid: &mut u64| {
            while let Ok(Some(s)) = csub.receive() {
                let c = *s.payload();
                if c.stamp.seq == want {
                    if c.is_valid() {
                        if pending.is_none() {
                            *pending = Some((c, now_ns()));
                        }
                    } else {
                        *invalid += 1;
                    }
                } else if c.stamp.seq < want {
                    *stale += 1;
                }
            }
        };
    for k in first..=last {
        if stopped(&stop) {
            break;
        }
        let mut late = 0;
        let sched;
        if lockstep {
            // The next tick as soon as command k-1 is here (or the timeout passed).
            let give_up = now_ns() + timeout.as_nanos() as u64;
            if k > first {
                drain(k - 1, &mut pending, &mut stale, &mut invalid);
                while pending.is_none() && now_ns() < give_up && !stopped(&stop) {
                    let _ = clis.timed_wait(|_| {}, Duration::from_millis(5));
                    drain(k - 1, &mut pending, &mut stale, &mut invalid);
                }
            }
            sched = now_ns();
        } else {
            sched = t0 + k * period_ns;
            // Between ticks, wait on the command event so arrivals are time-stamped when they
            // happen; then sleep to the tick on absolute time.
            if k > first {
                loop {
                    drain(k - 1, &mut pending, &mut stale, &mut invalid);
                    let left = sched.saturating_sub(now_ns());
                    if pending.is_some() || left < 200_000 {
                        break;
                    }
                    let _ = clis.timed_wait(|_| {}, Duration::from_nanos(left - 150_000));
                }
            }
            sleep_until(sched);
            late = now_ns().saturating_sub(sched);
            wake.record(late);
            if k > first {
                drain(k - 1, &mut pending, &mut stale, &mut invalid);
            }
        }
        if k > first {
            match pending.take() {
                Some((c, arrived)) => {
                    e2e.record(arrived.saturating_sub(prev_sched));
                    let cmd = Axes::new(c.duty[0], c.duty[1]);
                    if in_safe_state && io_ok_streak > 0 {
                        // Fresh valid commands again: leave the safe state through a ramp.
                        in_safe_state = false;
                        recovering = true;
                        if let Some(e) = episodes.last_mut() {
                            e.exit_tick = Some(k);
                        }
                    }
                    applied = if in_safe_state {
                        applied
                    } else if recovering {
                        slew(applied, cmd, ramp)
                    } else {
                        cmd
                    };
                    recovering = recovering && applied != cmd;
                    applied_n += u64::from(!in_safe_state);
                    consecutive_misses = 0;
                }
                None => {
                    missing += 1;
                    first_missing.get_or_insert(k - 1);
                    consecutive_misses += 1;
                }
            }
            if consecutive_misses >= cfg.stack.max_missed_commands && !in_safe_state {
                in_safe_state = true;
                safe_entries += 1;
                max_detection = max_detection.max(consecutive_misses);
                if episodes.len() < episodes.capacity() {
                    episodes.push(Episode {
                        entry_tick: k,
                        last_valid_tick: k - u64::from(consecutive_misses),
                        detection_ticks: consecutive_misses,
                        exit_tick: None,
                        cause: "commands",
                    });
                }
            }
            if in_safe_state {
                // Rotors ramped to zero.
                applied = slew(applied, Axes::splat(0.0), ramp_down);
            }
        }
        // Defence in depth: whatever happened above, a non-finite or out-of-range duty is
        // never handed to the actuators (counted: it must stay zero).
        if !(applied.is_finite() && applied.h.abs() <= 1.0 && applied.v.abs() <= 1.0) {
            invalid_applied += 1;
            applied = Axes::splat(0.0);
        }
        // The rig: drive the rotors, read the sensors. A failure of either puts the plant in
        // its safe state in this very tick; a failed read publishes nothing (a stale or made-up
        // measurement would be worse than a gap, which the stages detect).
        let write = rig.write(k, applied);
        let read = rig.read(k, applied);
        let io_error = match (&write, &read) {
            (Err(e), _) | (_, Err(e)) => Some(*e),
            _ => None,
        };
        if write.is_err() {
            io_write_failures += 1;
        }
        match read {
            Ok((m, truth)) => {
                let stamp = Stamp {
                    seq: k,
                    scheduled_ns: sched,
                    published_ns: now_ns(),
                };
                let truth = truth.unwrap_or_else(nan_state);
                send(&mpub, &mnot, MeasurementV1::new(stamp, &m, &truth, late));
            }
            Err(_) => io_read_failures += 1,
        }
        if let Some(e) = io_error {
            io_ok_streak = 0;
            if !in_safe_state {
                in_safe_state = true;
                recovering = false;
                safe_entries += 1;
                if episodes.len() < episodes.capacity() {
                    episodes.push(Episode {
                        entry_tick: k,
                        last_valid_tick: k,
                        detection_ticks: 0,
                        exit_tick: None,
                        cause: match e {
                            RigError::Read => "sensor read",
                            RigError::Write => "actuator write",
                        },
                    });
                }
            }
        } else {
            io_ok_streak = io_ok_streak.saturating_add(1);
        }
        rig.pass(dt);
        prev_sched = sched;
        ticks += 1;
        if let Some(c) = &ckpt {
            let counters = Counters {
                ticks,
                applied: applied_n,
                missing,
                stale,
                invalid,
                safe_entries,
                max_detection: u64::from(max_detection),
                invalid_applied,
            };
            c.publish(k + 1, &rig.state(), &counters, now_ns());
        }
        health.tick(ticks, k, e2e.deadline_misses, missing);
        hb.progress();
    }
    hb.stopping();
    // A clean end (complete or SIGTERM): the next start is a new run.
    if let Some(c) = ckpt {
        c.finish();
    }
    let loop_s = (now_ns().saturating_sub(loop_start)) as f64 / 1e9;
    // End of run (or stop): rotors off, then tell everyone downstream.
    let end = Stamp {
        seq: END_OF_RUN,
        scheduled_ns: now_ns(),
        published_ns: now_ns(),
    };
    let truth = rig.state();
    let m = rig
        .read(last + 1, Axes::splat(0.0))
        .map(|(m, _)| m)
        .unwrap_or(trms_core::plant::Measurement {
            angle: truth.angle,
            rate: Axes::splat(f64::NAN),
            applied_duty: Axes::splat(0.0),
        });
    send(&mpub, &mnot, MeasurementV1::new(end, &m, &truth, 0));
    let s = Summary {
        service: "plant",
        mode: cfg.stack.mode,
        ticks,
        loop_s,
        applied: applied_n,
        missing_commands: missing,
        first_missing_seq: first_missing,
        stale_commands: stale,
        invalid_commands: invalid,
        safe_state_entries: safe_entries,
        max_detection_ticks: max_detection,
        episodes,
        invalid_commands_applied: invalid_applied,
        wake_late_us: wake.summary(),
        e2e_us: e2e.summary(),
        rt,
        resumes,
        io_read_failures,
        io_write_failures,
    };
    write_report(
        &cfg.stack.log_dir,
        "plant.json",
        &s,
        &[(&wake, "wake.hgrm"), (&e2e, "e2e.hgrm")],
    );
    // Give the others a moment to read the end marker before our ports go away.
    std::thread::sleep(Duration::from_millis(200));
    exit::OK
}
