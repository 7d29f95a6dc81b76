//! trms-observer: wakes on Measurement k, estimates rates (Levant differentiators), propagates
//! the rotor states, runs the SMDO with delta1 of Command k-1, publishes Estimate k.
//!
//! Exit codes: 0 end of run or SIGINT/SIGTERM, 2 bad configuration, 3 transport failure,
//! 4 upstream silent (see `trms_runtime::silence`).

use std::path::PathBuf;
use std::time::Duration;
use trms_contract::samples::{CommandV2, EstimateV2, MeasurementV2, Stamp, Start};
use trms_contract::summary::ObserverSummary;
use trms_contract::topic::ServiceId;
use trms_core::Axes;
use trms_runtime::clock::now_ns;
use trms_runtime::health::{Figures, HealthReporter};
use trms_runtime::latency::Latency;
use trms_runtime::service::{exit, load, parse_args, write_report, OrExit};
use trms_runtime::stage::StageService;
use trms_runtime::transport::{Endpoint, Msg, Ports, Wake, LOOP_BUFFER};
use trms_runtime::waiter::Position;

#[derive(clap::Parser)]
struct Args {
    /// The stack's configuration (TOML: `trms config --stack` prints every key).
    #[arg(long)]
    config: PathBuf,
}

fn main() {
    // The ports drop at the end of `run`, which removes their shared memory.
    std::process::exit(run());
}

fn run() -> i32 {
    let a: Args = parse_args();
    let cfg = load(&a.config);
    // The observer's model is the controller's (`[model]`), not necessarily the plant's.
    let mut obs = trms_core::sim::build_observer(&cfg.core).or_exit(exit::CONFIG);
    let ports = Ports::open(&cfg, Endpoint::Service(ServiceId::Observer)).or_exit(exit::IPC);
    // Commands before measurements: the plant starts once it sees the measurement
    // subscriber, and the observer must then already receive delta1 of every command.
    let mut cmds = ports
        .subscriber::<CommandV2>(Wake::Polled, LOOP_BUFFER)
        .or_exit(exit::IPC);
    let mut svc = StageService::<MeasurementV2, EstimateV2>::open(
        ports,
        ServiceId::Observer,
        Position::Measurement,
    )
    .or_exit(exit::IPC);
    let d = cfg.stack.deadlines_us;
    let (mut compute, mut levant) = (
        Latency::new(d.observer * 1000),
        Latency::new(d.levant * 1000),
    );
    let mut without_cmd = 0u64;
    let mut last_cmd: Option<CommandV2> = None;
    // The first sample of this process starts the observer afresh; a gap restarts it.
    let mut last_k: Option<u64> = None;
    let code = svc.run(
        &mut |m: &MeasurementV2, after_gap: bool, health: &mut HealthReporter| {
            let k = m.stamp.seq;
            let start = match last_k {
                None => Start::NewProcess,
                Some(l) if after_gap => {
                    obs.restart_after_gap(k.saturating_sub(l + 1));
                    Start::AfterGap
                }
                Some(_) => Start::Continuing,
            };
            last_k = Some(k);
            while let Ok(Some(c)) = cmds.try_receive() {
                if let Msg::Whole(c) = c {
                    if last_cmd.is_none_or(|l| c.stamp.seq > l.stamp.seq) {
                        last_cmd = Some(c);
                    }
                }
            }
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
            health.tick(Figures {
                processed: compute.h.len(),
                last_seq: k,
                deadline_misses: compute.deadline_misses,
                missing: without_cmd,
            });
            EstimateV2::new(Stamp::default(), &e, dt, levant_ns, prev, start)
        },
    );
    let s = ObserverSummary {
        stage: svc.report(),
        without_previous_command: without_cmd,
        observer_compute_us: compute.summary(),
        levant_compute_us: levant.summary(),
    };
    write_report(
        &cfg.stack.log_dir,
        0,
        &s,
        &[
            (&compute, "observer-compute"),
            (&levant, "levant-compute"),
            (&svc.stats.hop, "hop-plant-observer"),
            (&svc.stats.send, "send-estimate"),
        ],
    );
    std::thread::sleep(Duration::from_millis(100));
    code
}
