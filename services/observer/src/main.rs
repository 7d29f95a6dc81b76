//! trms-observer: wakes on Measurement k, estimates rates (Levant differentiators), propagates
//! the rotor states, runs the SMDO with delta1 of Command k-1, publishes Estimate k.
//!
//! Exit codes: 0 end of run or SIGINT/SIGTERM, 2 bad configuration, 3 iceoryx2 failure,
//! 4 no measurement for 5 s.

use clap::Parser;
use serde::Serialize;
use std::path::PathBuf;
use std::time::Duration;
use trms_core::observer::Observer;
use trms_core::Axes;
use trms_ipc::cli::{exit, fail, load, stop_flag, write_report};
use trms_ipc::ports::{node, open, send, Topic};
use trms_ipc::samples::{CommandV1, EstimateV1, MeasurementV1, Stamp};
use trms_ipc::stage::run_stage;
use trms_ipc::timing::{now_ns, Latency, LatencySummary};

#[derive(Parser)]
struct Args {
    #[arg(long)]
    config: PathBuf,
}

#[derive(Serialize)]
struct Summary {
    service: &'static str,
    gap_restarts: u64,
    estimates: u64,
    without_previous_command: u64,
    hop_us: LatencySummary,
    observer_compute_us: LatencySummary,
    levant_compute_us: LatencySummary,
}

fn main() {
    // The ports and the node drop at the end of `run`, which removes their shared memory.
    std::process::exit(run());
}

fn run() -> i32 {
    let a = Args::parse();
    let cfg = load(&a.config).unwrap_or_else(|e| fail(exit::CONFIG, e));
    let model = cfg.core.model().unwrap_or_else(|e| fail(exit::CONFIG, e));
    let mut obs = Observer::new(model, cfg.core.observer, cfg.core.loop_.dt())
        .unwrap_or_else(|e| fail(exit::CONFIG, e));
    let ice = cfg.iceoryx().unwrap_or_else(|e| fail(exit::CONFIG, e));
    let node = node(&ice, "observer").unwrap_or_else(|e| fail(exit::IPC, e));
    let inst = &cfg.stack.instance;
    // Commands before measurements: the plant starts once it sees the measurement
    // subscriber, and the observer must then already receive delta1 of every command.
    let (csub, _) = open::<CommandV1>(&node, inst, Topic::Command)
        .and_then(|c| c.subscriber(16))
        .unwrap_or_else(|e| fail(exit::IPC, e));
    let rx = open::<MeasurementV1>(&node, inst, Topic::Measurement)
        .and_then(|c| c.subscriber(16))
        .unwrap_or_else(|e| fail(exit::IPC, e));
    let (epub, enot) = open::<EstimateV1>(&node, inst, Topic::Estimate)
        .and_then(|c| c.publisher())
        .unwrap_or_else(|e| fail(exit::IPC, e));
    let stop = stop_flag();
    // Before the real-time setup: the watchdog thread must not inherit SCHED_FIFO.
    let mut hb = trms_ipc::notify::Heartbeat::start();
    let mut health =
        trms_ipc::ports::HealthReporter::new(&node, inst, 2).unwrap_or_else(|e| fail(exit::IPC, e));
    let _rt = trms_ipc::rt::setup(cfg.stack.rt_priority, cfg.stack.cpu);
    hb.ready("ports up, waiting for input");
    let d = cfg.stack.deadlines_us;
    let (mut hop, mut compute, mut levant) = (
        Latency::new(d.hop * 1000),
        Latency::new(d.observer * 1000),
        Latency::new(d.levant * 1000),
    );
    let (mut estimates, mut without_cmd) = (0u64, 0u64);
    let mut last_cmd: Option<CommandV1> = None;
    let end = run_stage(
        &rx,
        &cfg.stack,
        trms_ipc::stage::Lifecycle {
            stop: &stop,
            heartbeat: &hb,
        },
        "measurement",
        &mut hop,
        |m: &MeasurementV1, after_gap| {
            if after_gap {
                obs.restart();
            }
            while let Ok(Some(c)) = csub.receive() {
                let c = *c.payload();
                if last_cmd.is_none_or(|l| c.stamp.seq > l.stamp.seq) {
                    last_cmd = Some(c);
                }
            }
            let k = m.stamp.seq;
            let prev = last_cmd
                .filter(|c| k > 0 && c.stamp.seq == k - 1)
                .map(|c| Axes::new(c.delta1[0], c.delta1[1]));
            if k > 0 && prev.is_none() {
                without_cmd += 1;
            }
            let t0 = now_ns();
            let (e, levant_ns) = obs.step_timed(&m.measurement(), prev, now_ns);
            let dt = now_ns().saturating_sub(t0);
            compute.record(dt);
            levant.record(levant_ns);
            let stamp = Stamp {
                seq: k,
                scheduled_ns: m.stamp.scheduled_ns,
                published_ns: now_ns(),
            };
            send(&epub, &enot, EstimateV1::new(stamp, &e, dt, levant_ns));
            estimates += 1;
            health.tick(estimates, k, compute.deadline_misses, without_cmd);
        },
        |m| {
            send(
                &epub,
                &enot,
                EstimateV1 {
                    stamp: m.stamp,
                    ..Default::default()
                },
            );
        },
    );
    let (code, gap_restarts) = (end.code, end.gap_restarts);
    hb.stopping();
    let s = Summary {
        service: "observer",
        gap_restarts,
        estimates,
        without_previous_command: without_cmd,
        hop_us: hop.summary(),
        observer_compute_us: compute.summary(),
        levant_compute_us: levant.summary(),
    };
    write_report(
        &cfg.stack.log_dir,
        "observer.json",
        &s,
        &[
            (&compute, "observer-compute.hgrm"),
            (&levant, "levant-compute.hgrm"),
            (&hop, "hop-plant-observer.hgrm"),
        ],
    );
    std::thread::sleep(Duration::from_millis(100));
    code
}
