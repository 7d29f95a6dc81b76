//! trms-controller: wakes on Estimate k; reference, integral sliding surface, virtual control,
//! Levant differentiator of delta1, backstepping; publishes Command k (applied at tick k+1).
//!
//! Exit codes: 0 end of run or SIGINT/SIGTERM, 2 bad configuration, 3 iceoryx2 failure,
//! 4 no estimate for 5 s.

use clap::Parser;
use serde::Serialize;
use std::path::PathBuf;
use std::time::Duration;
use trms_core::control::LawKind;
use trms_core::sim::build_loop;
use trms_ipc::cli::{exit, fail, load, stop_flag, write_report};
use trms_ipc::ports::{node, open, send, Topic};
use trms_ipc::samples::{CommandV1, EstimateV1, Stamp};
use trms_ipc::stage::run_stage;
use trms_ipc::timing::{now_ns, Latency, LatencySummary};

#[derive(Parser)]
struct Args {
    /// The stack's configuration (TOML: `trms config --stack` prints every key).
    #[arg(long)]
    config: PathBuf,
    #[arg(long, help = trms_core::scenario::SCENARIO_HELP)]
    scenario: String,
    /// Control law: smdo-smc, pid or smc.
    #[arg(long, default_value = "smdo-smc")]
    controller: String,
}

#[derive(Serialize)]
struct Summary {
    service: &'static str,
    gap_restarts: u64,
    commands: u64,
    hop_us: LatencySummary,
    controller_compute_us: LatencySummary,
}

fn main() {
    // The ports and the node drop at the end of `run`, which removes their shared memory.
    std::process::exit(run());
}

fn run() -> i32 {
    let a = Args::parse();
    let cfg = load(&a.config).unwrap_or_else(|e| fail(exit::CONFIG, e));
    let law: LawKind = a
        .controller
        .parse()
        .unwrap_or_else(|e: String| fail(exit::CONFIG, e));
    let (sc, _) = trms_ipc::cli::scenario(&cfg, &a.scenario);
    let (_, mut ctl) = build_loop(&cfg.core, &sc, law).unwrap_or_else(|e| fail(exit::CONFIG, e));
    let ice = cfg.iceoryx().unwrap_or_else(|e| fail(exit::CONFIG, e));
    let node = node(&ice, "controller").unwrap_or_else(|e| fail(exit::IPC, e));
    let inst = &cfg.stack.instance;
    let rx = open::<EstimateV1>(&node, inst, Topic::Estimate)
        .and_then(|c| c.subscriber(16))
        .unwrap_or_else(|e| fail(exit::IPC, e));
    let (cpub, cnot) = open::<CommandV1>(&node, inst, Topic::Command)
        .and_then(|c| c.publisher())
        .unwrap_or_else(|e| fail(exit::IPC, e));
    let stop = stop_flag();
    // Before the real-time setup: the watchdog thread must not inherit SCHED_FIFO.
    let mut hb = trms_ipc::notify::Heartbeat::start();
    let mut health =
        trms_ipc::ports::HealthReporter::new(&node, inst, 3).unwrap_or_else(|e| fail(exit::IPC, e));
    let _rt = trms_ipc::rt::setup(cfg.stack.rt_priority, cfg.stack.cpu);
    hb.ready("ports up, waiting for input");
    let d = cfg.stack.deadlines_us;
    let (mut hop, mut compute) = (
        Latency::new(d.hop * 1000),
        Latency::new(d.controller * 1000),
    );
    let mut commands = 0u64;
    let end = run_stage(
        &rx,
        &cfg.stack,
        trms_ipc::stage::Lifecycle {
            stop: &stop,
            heartbeat: &hb,
        },
        "estimate",
        &mut hop,
        |e: &EstimateV1, after_gap| {
            if after_gap {
                ctl.restart();
            }
            let t0 = now_ns();
            let (r, c) = ctl.step(e.stamp.seq, &e.estimate());
            let dt = now_ns().saturating_sub(t0);
            compute.record(dt);
            let stamp = Stamp {
                seq: e.stamp.seq,
                scheduled_ns: e.stamp.scheduled_ns,
                published_ns: now_ns(),
            };
            send(&cpub, &cnot, CommandV1::new(stamp, &c, &r, dt));
            commands += 1;
            health.tick(commands, e.stamp.seq, compute.deadline_misses, 0);
        },
        |e| {
            send(
                &cpub,
                &cnot,
                CommandV1 {
                    stamp: e.stamp,
                    ..Default::default()
                },
            );
        },
    );
    let (code, gap_restarts) = (end.code, end.gap_restarts);
    hb.stopping();
    let s = Summary {
        service: "controller",
        gap_restarts,
        commands,
        hop_us: hop.summary(),
        controller_compute_us: compute.summary(),
    };
    write_report(
        &cfg.stack.log_dir,
        "controller.json",
        &s,
        &[
            (&compute, "controller-compute.hgrm"),
            (&hop, "hop-observer-controller.hgrm"),
        ],
    );
    std::thread::sleep(Duration::from_millis(100));
    code
}
