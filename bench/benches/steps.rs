//! Micro-benchmarks of every step function of the control core, and whole-scenario
//! throughput. The SMDO-SMC benches run the default configuration, so they include the
//! planner's per-tick work (one unit of its optimisation and one step of its model), averaged
//! over the ticks criterion runs; `loop_thread_cpu_per_tick_plan_worker` runs that
//! optimisation on the planner's worker thread, as the controller service does (`_paced`:
//! with the worker given each block's time, as in the stack);
//! `..._paper_law` is the paper's law without a plan. Run with `cargo bench -p trms-bench`;
//! criterion reports medians with confidence intervals in `target/criterion/`.

use criterion::{black_box, criterion_group, criterion_main, Criterion};
use nix::time::{clock_gettime, ClockId};
use std::time::Duration;
use trms_core::config::Config;
use trms_core::control::LawKind;
use trms_core::levant::{Levant1, Levant2};
use trms_core::model::{Model, PlantInputs, RateState};
use trms_core::plant::{Faults, Measurement, Plant};
use trms_core::scenario::{Scenario, ScenarioName};
use trms_core::sim::{build_loop, run_built_loop, run_closed_loop};
use trms_core::Axes;

fn plant(c: &mut Criterion) {
    let model = Model::default();
    let x0 = RateState {
        angle: Axes::new(0.1, -0.2),
        rate: Axes::new(0.1, 0.2),
        rotor: Axes::new(0.2, 0.7),
    };
    let mut p = Plant::new(model, &x0, Faults::default(), 1e-3);
    c.bench_function("plant_step_1ms_rk4", |b| {
        b.iter(|| p.advance(black_box(Axes::new(0.2, 0.8)), 1e-3))
    });
    let inp = PlantInputs {
        duty: Axes::new(0.2, 0.8),
        thrust_scale: Axes::splat(1.0),
        load_torque: Axes::splat(0.0),
        pitch_load_per_cos: 0.0,
    };
    let x = [0.1, -0.2, 0.001, 0.002, 0.2, 0.7];
    c.bench_function("plant_derivative", |b| {
        b.iter(|| model.derivative(black_box(&x), &inp))
    });
}

fn levant(c: &mut Criterion) {
    let mut d1 = Levant1::new(2.0, 1e-3);
    let mut d2 = Levant2::new(2.0, 1e-3);
    let mut k = 0u64;
    c.bench_function("levant1_step", |b| {
        b.iter(|| {
            k += 1;
            d1.step(black_box((k as f64 * 1e-3).sin()))
        })
    });
    c.bench_function("levant2_step", |b| {
        b.iter(|| {
            k += 1;
            d2.step(black_box((k as f64 * 1e-3).sin()))
        })
    });
}

fn observer_controller(c: &mut Criterion) {
    let cfg = Config::default();
    let sc = Scenario::new(ScenarioName::Sine, &cfg.model().unwrap());
    let (mut obs, mut ctl) = build_loop(&cfg, &sc, LawKind::SmdoSmc).unwrap();
    let mut m = Measurement {
        angle: Axes::new(0.0, -0.5),
        rate: Axes::splat(f64::NAN),
        applied_duty: Axes::new(0.1, 0.8),
    };
    let est = obs.step(&m, None);
    let mut k = 0u64;
    c.bench_function("observer_step", |b| {
        b.iter(|| {
            k += 1;
            m.angle.h = 1e-4 * (k % 100) as f64;
            obs.step(black_box(&m), Some(Axes::new(0.1, 0.6)))
        })
    });
    c.bench_function("controller_step_smdo_smc", |b| {
        b.iter(|| {
            k += 1;
            ctl.step(k, black_box(&est))
        })
    });
    c.bench_function("observer_plus_controller_step", |b| {
        b.iter(|| {
            k += 1;
            m.angle.h = 1e-4 * (k % 100) as f64;
            let e = obs.step(black_box(&m), Some(Axes::new(0.1, 0.6)));
            ctl.step(k, &e)
        })
    });
    // The loop thread's CPU time per tick, with the planner's iterations inline and on its
    // worker thread (as the controller service runs them). CPU time, not wall time. Ticked
    // back to back, a block lasts ~0.1 ms instead of 100 ms and the worker is often still at
    // its iteration when the block ends: the loop then waits for it, spinning first, and the
    // spin is CPU time (`perf`: a quarter of the samples). `..._worker_paced` sleeps at each
    // block's end long enough for the worker to finish, as the stack's ticks 1 ms apart give
    // it a whole block: the loop's own cost per tick.
    let block_ticks = (cfg.plan.block_s * cfg.loop_.rate_hz).round() as u64;
    for (name, worker, paced) in [
        ("inline", false, false),
        ("worker", true, false),
        ("worker_paced", true, true),
    ] {
        let (mut o, mut c2) = build_loop(&cfg, &sc, LawKind::SmdoSmc).unwrap();
        if worker {
            c2.solve_plan_on_worker().unwrap();
        }
        o.step(&m, None);
        c.bench_function(&format!("loop_thread_cpu_per_tick_plan_{name}"), |b| {
            b.iter_custom(|iters| {
                let t0 = thread_cpu();
                for _ in 0..iters {
                    k += 1;
                    m.angle.h = 1e-4 * (k % 100) as f64;
                    let e = o.step(black_box(&m), Some(Axes::new(0.1, 0.6)));
                    black_box(c2.step(k, &e));
                    c2.after_output();
                    if paced && k % block_ticks == block_ticks - 1 {
                        std::thread::sleep(Duration::from_micros(500));
                    }
                }
                thread_cpu() - t0
            })
        });
    }
    // The paper's law (no plan, Levant rates) in the same session, as the baseline.
    let paper = cfg.with_paper_law();
    let (mut pobs, mut pctl) = build_loop(&paper, &sc, LawKind::SmdoSmc).unwrap();
    pobs.step(&m, None);
    c.bench_function("observer_plus_controller_step_paper_law", |b| {
        b.iter(|| {
            k += 1;
            m.angle.h = 1e-4 * (k % 100) as f64;
            let e = pobs.step(black_box(&m), Some(Axes::new(0.1, 0.6)));
            pctl.step(k, &e)
        })
    });
    for law in [LawKind::Pid, LawKind::Smc] {
        let (_, mut ctl) = build_loop(&cfg, &sc, law).unwrap();
        c.bench_function(&format!("controller_step_{}", law.name()), |b| {
            b.iter(|| {
                k += 1;
                ctl.step(k, black_box(&est))
            })
        });
    }
}

/// This thread's CPU time.
fn thread_cpu() -> Duration {
    let t = clock_gettime(ClockId::CLOCK_THREAD_CPUTIME_ID).expect("thread CPU clock");
    Duration::new(t.tv_sec() as u64, t.tv_nsec() as u32)
}

fn scenario(c: &mut Criterion) {
    let cfg = Config::default();
    let mut g = c.benchmark_group("scenario_50s");
    g.sample_size(10);
    for name in [ScenarioName::Square, ScenarioName::Sine] {
        let sc = Scenario::new(name, &cfg.model().unwrap());
        g.bench_function(name.name(), |b| {
            b.iter(|| run_closed_loop(&cfg, &sc, LawKind::SmdoSmc, 50.0, |_| {}).unwrap())
        });
        // As `trms sim` runs it: the planner's iterations on their worker thread.
        g.bench_function(format!("{}_plan_worker", name.name()), |b| {
            b.iter(|| {
                let mut built = build_loop(&cfg, &sc, LawKind::SmdoSmc).unwrap();
                built.1.solve_plan_on_worker().unwrap();
                run_built_loop(built, &cfg, &sc, 50.0, |_| {}).unwrap()
            })
        });
    }
    g.finish();
}

criterion_group!(benches, plant, levant, observer_controller, scenario);
criterion_main!(benches);
