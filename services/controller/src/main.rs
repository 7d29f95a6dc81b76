//! trms-controller: wakes on Estimate k; reference, integral sliding surface, virtual control,
//! Levant differentiator of delta1, backstepping; publishes Command k (applied at tick k+1).
//!
//! Exit codes: 0 end of run or SIGINT/SIGTERM, 2 bad configuration, 3 transport failure,
//! 4 upstream silent (see `trms_runtime::silence`).

use std::path::PathBuf;
use std::time::Duration;
use trms_contract::samples::{CommandV2, EstimateV2, Stamp};
use trms_contract::stack::PlanSolve;
use trms_contract::summary::ControllerSummary;
use trms_contract::topic::ServiceId;
use trms_core::control::{Controller, LawKind};
use trms_core::scenario::{Scenario, ScenarioName};
use trms_core::sim::build_loop;
use trms_runtime::clock::now_ns;
use trms_runtime::health::{Figures, HealthReporter};
use trms_runtime::latency::Latency;
use trms_runtime::service::{exit, load, parse_args, write_report, OrExit};
use trms_runtime::stage::{StageService, Step};
use trms_runtime::transport::{Endpoint, Ports};
use trms_runtime::waiter::Position;

#[derive(clap::Parser)]
struct Args {
    /// The stack's configuration (TOML: `trms config --stack` prints every key).
    #[arg(long)]
    config: PathBuf,
    #[arg(long, value_enum)]
    scenario: ScenarioName,
    #[arg(long, value_enum, default_value = "smdo-smc")]
    controller: LawKind,
}

fn main() {
    // The ports drop at the end of `run`, which removes their shared memory.
    std::process::exit(run());
}

/// The controller's step in the stage loop: the command, then (once it is out) the planner's
/// wake-up, which must not delay it.
struct ControllerStage {
    ctl: Controller,
    /// The step alone, input in hand to command computed.
    compute: Latency,
    /// The first sample of this process starts the controller afresh, as a gap does.
    fresh: bool,
}

impl Step<EstimateV2, CommandV2> for ControllerStage {
    fn step(&mut self, e: &EstimateV2, after_gap: bool, health: &mut HealthReporter) -> CommandV2 {
        if after_gap {
            self.ctl.restart();
        }
        let restarted = std::mem::take(&mut self.fresh) || after_gap;
        let t0 = now_ns();
        let (r, c) = self.ctl.step(e.stamp.seq, &e.estimate());
        let dt = now_ns().saturating_sub(t0);
        self.compute.record(dt);
        health.tick(Figures {
            processed: self.compute.h.len(),
            last_seq: e.stamp.seq,
            deadline_misses: self.compute.deadline_misses,
            missing: 0,
        });
        CommandV2::new(Stamp::default(), &c, &r, dt, restarted)
    }

    fn after_publish(&mut self) {
        self.ctl.after_output();
    }
}

fn run() -> i32 {
    let a: Args = parse_args();
    let cfg = load(&a.config);
    let model = cfg.core.model().or_exit(exit::CONFIG);
    let sc = Scenario::new(a.scenario, &model);
    let (_, mut ctl) = build_loop(&cfg.core, &sc, a.controller).or_exit(exit::CONFIG);
    // Before the loop thread turns real-time: the worker keeps SCHED_OTHER.
    if cfg.stack.plan_solve == PlanSolve::Worker {
        if let Err(e) = ctl.solve_plan_on_worker() {
            eprintln!("warning: no planner thread ({e}); planning on the loop thread");
        }
    }
    let ports = Ports::open(&cfg, Endpoint::Service(ServiceId::Controller)).or_exit(exit::IPC);
    let mut svc = StageService::<EstimateV2, CommandV2>::open(
        ports,
        ServiceId::Controller,
        Position::Estimate,
    )
    .or_exit(exit::IPC);
    let mut stage = ControllerStage {
        ctl,
        compute: Latency::new(cfg.stack.deadlines_us.controller * 1000),
        fresh: true,
    };
    let code = svc.run(&mut stage);
    let compute = stage.compute;
    let s = ControllerSummary {
        stage: svc.report(),
        controller_compute_us: compute.summary(),
    };
    write_report(
        &cfg.stack.log_dir,
        0,
        &s,
        &[
            (&compute, "controller-compute"),
            (&svc.stats.hop, "hop-observer-controller"),
            (&svc.stats.send, "send-command"),
        ],
    );
    std::thread::sleep(Duration::from_millis(100));
    code
}
