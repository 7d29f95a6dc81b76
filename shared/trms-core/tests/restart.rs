//! A restart of the step functions (after a gap upstream) must leave them exactly as a fresh
//! process has them: the stack restarts in place after a gap and starts a new process after a
//! crash, and a replay of the run can only follow both if they are the same.

use trms_core::config::Config;
use trms_core::control::LawKind;
use trms_core::scenario::{Scenario, ScenarioName};
use trms_core::sim::{build_loop, run_closed_loop, TickRecord};

fn same(a: f64, b: f64) -> bool {
    a.to_bits() == b.to_bits()
}

#[test]
fn a_restarted_observer_and_controller_equal_fresh_ones() {
    for law in LawKind::ALL {
        for name in [ScenarioName::Square, ScenarioName::StabilizeLoe] {
            let cfg = Config::default();
            let sc = Scenario::new(name, &cfg.model().unwrap());
            let mut recs: Vec<TickRecord> = Vec::new();
            run_closed_loop(&cfg, &sc, law, 12.0, |r| recs.push(*r)).unwrap();
            // Used for 6 s (a plan under way, integrators wound), then restarted at 6 s.
            let (mut obs_a, mut ctl_a) = build_loop(&cfg, &sc, law).unwrap();
            for r in &recs[..6000] {
                let e = obs_a.step(&r.measurement, Some(r.command.delta1));
                ctl_a.step(r.k, &e);
            }
            obs_a.restart();
            ctl_a.restart();
            let (mut obs_b, mut ctl_b) = build_loop(&cfg, &sc, law).unwrap();
            for r in &recs[6000..] {
                let d = Some(r.command.delta1);
                let (ea, eb) = (obs_a.step(&r.measurement, d), obs_b.step(&r.measurement, d));
                assert!(
                    same(ea.rate.h, eb.rate.h) && same(ea.disturbance.v, eb.disturbance.v),
                    "{law:?} {name:?} tick {}: observer {ea:?} vs fresh {eb:?}",
                    r.k
                );
                let ((_, ca), (_, cb)) = (ctl_a.step(r.k, &ea), ctl_b.step(r.k, &eb));
                assert!(
                    same(ca.duty.h, cb.duty.h) && same(ca.duty.v, cb.duty.v),
                    "{law:?} {name:?} tick {}: controller {ca:?} vs fresh {cb:?}",
                    r.k
                );
            }
        }
    }
}
