//! trms-plant: the clock master and the hardware boundary.
//!
//! Each tick it applies command k-1 through the safety gate, drives and reads the rig, and
//! publishes Measurement k (see [`ticks`]). The rig is the simulator or a DAQ board over
//! comedi, as `[rig]` says (see [`trms_plant::rig`]).
//!
//! Restarted after a crash (SIGKILL, a fault), it resumes the run from its checkpoint
//! (see [`checkpoint`]) instead of starting the scenario again.
//!
//! Exit codes: 0 run complete or stopped by SIGINT/SIGTERM (rotors commanded to zero first),
//! 2 bad configuration (also: no comedilib, no board, a channel map that does not fit the
//! board), 3 transport failure.

mod checkpoint;
#[cfg(test)]
mod loop_tests;
mod ticks;

use checkpoint::{Checkpoint, Counters, Resumed};
use std::path::PathBuf;
use std::time::Duration;
use ticks::{Life, PlantLoop, Schedule, Stats};
use trms_contract::samples::{CommandV2, MeasurementV2};
use trms_contract::stack::{Mode, StackConfig};
use trms_contract::summary::PlantSummary;
use trms_contract::topic::ServiceId;
use trms_core::gate::{Gate, GateConfig};
use trms_core::plant::{Plant, Sensor};
use trms_core::scenario::{Scenario, ScenarioName};
use trms_core::Axes;
use trms_plant::rig::{self, PlantRig, SimRig};
use trms_runtime::clock::now_ns;
use trms_runtime::health::HealthReporter;
use trms_runtime::heartbeat::Heartbeat;
use trms_runtime::service::{exit, fail, load, parse_args, stop_flag, write_report};
use trms_runtime::transport::{Endpoint, Ports, Wake};
use trms_runtime::waiter::{Position, Waiter};

#[derive(clap::Parser)]
struct Args {
    /// The stack's configuration (TOML: `trms config --stack` prints every key).
    #[arg(long)]
    config: PathBuf,
    #[arg(long, value_enum)]
    scenario: ScenarioName,
    /// Simulated time, s (default: the scenario's).
    #[arg(long)]
    duration: Option<f64>,
}

fn main() {
    // The ports drop at the end of `run`, which removes their shared memory.
    std::process::exit(run());
}

/// Where this process starts: the first tick, its schedule, the state, and what earlier
/// processes of the run left (a resumed plant).
struct Start {
    t0_ns: u64,
    first: u64,
    state: trms_core::model::RateState,
    base: Counters,
    resumes: Vec<Resumed>,
    /// The checkpoint resumed from (None: a fresh run).
    from: Option<Checkpoint>,
}

/// How far ahead of now a resumed plant schedules its first tick. What is left to do by then
/// (checkpoint thread, real-time setup, the loop's state) took 3.7-4.4 ms in four restarts;
/// every period of lead is one more with the rotors off (the fresh start's 50 periods made
/// outages the loop could not ride out in its band).
const RESUME_LEAD_PERIODS: u64 = 10;

fn start_point(cfg: &StackConfig, sc: &Scenario, period_ns: u64) -> Start {
    let resume = (cfg.stack.mode == Mode::Realtime)
        .then(|| checkpoint::load(&cfg.stack.log_dir, &cfg.stack.instance, period_ns, now_ns()))
        .flatten();
    let Some(c) = resume else {
        return Start {
            t0_ns: now_ns() + 50 * period_ns,
            first: 0,
            state: sc.x0,
            base: Counters::default(),
            resumes: Vec::new(),
            from: None,
        };
    };
    // The first tick soon, on the run's own schedule: the rotors are off until then.
    let due = now_ns() + RESUME_LEAD_PERIODS * period_ns;
    let first = due
        .saturating_sub(c.t0_ns)
        .div_ceil(period_ns)
        .max(c.next_k);
    let mut resumes = c.resumes.clone();
    resumes.push(Resumed {
        from_tick: c.next_k,
        at_tick: first,
    });
    eprintln!(
        "resuming at tick {first} from the checkpoint of tick {} (rotors off in between)",
        c.next_k
    );
    Start {
        t0_ns: c.t0_ns,
        first,
        state: c.state(),
        base: c.counters,
        resumes,
        from: Some(c),
    }
}

fn run() -> i32 {
    let a: Args = parse_args();
    let cfg = load(&a.config);
    let model = cfg.core.model().unwrap_or_else(|e| fail(exit::CONFIG, e));
    let sc = Scenario::new(a.scenario, &model);
    let dt = cfg.core.loop_.dt();
    // The hardware first: without it there is nothing to run (the rotors are set to zero).
    let hardware = rig::open(&cfg.rig, dt).unwrap_or_else(|e| fail(exit::CONFIG, e));
    let period_ns = (dt * 1e9).round() as u64;
    let last = (a.duration.unwrap_or(sc.duration_s) / dt).round() as u64;
    let ports = Ports::open(&cfg, Endpoint::Service(ServiceId::Plant))
        .unwrap_or_else(|e| fail(exit::IPC, e));
    let tx = ports.publisher().unwrap_or_else(|e| fail(exit::IPC, e));
    let rx = ports
        .subscriber(Wake::Woken, 16)
        .unwrap_or_else(|e| fail(exit::IPC, e));
    let mut health =
        HealthReporter::new(&ports, ServiceId::Plant).unwrap_or_else(|e| fail(exit::IPC, e));
    ports.mark_ready().unwrap_or_else(|e| fail(exit::IPC, e));
    // Ready once the ports exist (systemd starts the other services after this), then wait
    // for the loop to be wired. The watchdog thread starts here, before the real-time setup.
    let mut hb = Heartbeat::start();
    hb.ready("ports up, waiting for the loop to be wired");
    let wait = Duration::from_millis(cfg.stack.wait_for_peers_ms);
    let wired =
        |p: &Ports| p.receivers_present::<MeasurementV2>() && p.publisher_present::<CommandV2>();
    if !ports.await_peers(wait, wired, || hb.alive()) && !wait.is_zero() {
        eprintln!("warning: starting before the loop is wired (observer/controller missing?)");
    }
    let stop = stop_flag();
    let start = start_point(&cfg, &sc, period_ns);
    // Before the real-time setup: the checkpoint thread stays SCHED_OTHER.
    let ckpt = (cfg.stack.mode == Mode::Realtime).then(|| {
        checkpoint::Writer::start(
            &cfg.stack.log_dir,
            &cfg.stack.instance,
            start.t0_ns,
            period_ns,
            start.resumes.clone(),
            start
                .from
                .as_ref()
                .map_or(Vec::new(), |c| c.episodes.clone()),
        )
    });
    let rt = trms_runtime::rt::setup(cfg.stack.rt_priority, cfg.stack.cpu);

    let mut plant = Plant::new(
        model,
        &start.state,
        sc.faults.overlay(&cfg.core.faults),
        dt / f64::from(cfg.core.loop_.plant_substeps),
    );
    if let Some(c) = &start.from {
        // The outage: the beam moves on with the rotors off (the drive's output watchdog).
        plant.advance(Axes::splat(0.0), (start.first - c.next_k) as f64 * dt);
    }
    let s = &cfg.stack;
    let gate_cfg = GateConfig {
        max_missed: s.max_missed_commands,
        ramp_out_per_tick: s.safe_ramp_per_s * dt,
        ramp_down_per_tick: s.safe_ramp_down_per_s * dt,
    };
    let mut lp = PlantLoop {
        gate: match &start.from {
            Some(_) => Gate::resumed(gate_cfg, start.base.gate),
            None => Gate::new(gate_cfg),
        },
        rig: hardware
            .into_rig(|| SimRig::new(plant, Sensor::new(cfg.core.sensor), s.io_faults.clone(), dt)),
        tx,
        rx,
        tick_wait: Waiter::new(s.wait, s.spin_us, Position::TickStart),
        command_wait: Waiter::new(s.wait, s.spin_us, Position::Command),
        schedule: Schedule {
            mode: s.mode,
            t0_ns: start.t0_ns,
            period_ns,
            first: start.first,
            last,
            lockstep_timeout_ns: s.lockstep_timeout_ms * 1_000_000,
        },
        stats: Stats::new(
            &s.deadlines_us,
            start
                .from
                .as_ref()
                .map_or(Vec::new(), |c| c.episodes.clone()),
        ),
        dt,
    };
    let loop_start = now_ns();
    let result = lp.run(Life {
        stop: &stop,
        heartbeat: &hb,
        health: &mut health,
        checkpoint: ckpt.as_ref(),
        base_ticks: start.base.ticks,
    });
    let loop_s = now_ns().saturating_sub(loop_start) as f64 / 1e9;
    hb.stopping();
    // A clean end (complete or SIGTERM): the next start is a new run.
    if let Some(c) = ckpt {
        c.finish();
    }
    lp.finish();
    let code = match result {
        Ok(()) => exit::OK,
        Err(e) => {
            eprintln!("error: {e}");
            exit::IPC
        }
    };
    report(&cfg, &lp, start.base.ticks, loop_s, rt, start.resumes);
    // Give the others a moment to read the end marker before our ports go away.
    std::thread::sleep(Duration::from_millis(200));
    code
}

fn report(
    cfg: &StackConfig,
    lp: &PlantLoop<PlantRig>,
    base_ticks: u64,
    loop_s: f64,
    rt: trms_runtime::rt::RtReport,
    resumes: Vec<Resumed>,
) {
    let st = &lp.stats;
    let s = PlantSummary {
        mode: cfg.stack.mode,
        transport: cfg.stack.transport,
        ticks: base_ticks + st.ticks,
        loop_s,
        gate: *lp.gate.counters(),
        first_missing_seq: st.first_missing,
        episodes: st.episodes.clone(),
        wake_late_us: st.wake.summary(),
        e2e_us: st.e2e.summary(),
        hop_us: st.hop.summary(),
        send_us: st.send.summary(),
        send: lp.tx.stats(),
        tick_wait: lp.tick_wait.report(),
        command_wait: lp.command_wait.report(),
        corrupt_inputs: st.corrupt,
        rt,
        resumes,
        io_read_failures: st.io_read_failures,
        io_write_failures: st.io_write_failures,
    };
    write_report(
        &cfg.stack.log_dir,
        0,
        &s,
        &[
            (&st.wake, "wake"),
            (&st.e2e, "e2e"),
            (&st.hop, "hop-controller-plant"),
            (&st.send, "send-measurement"),
        ],
    );
}
