//! Closed-loop behaviour of the default configuration on every scenario.
//!
//! Where the targets are met, the test asserts the target; where physics or the
//! current tuning does not reach them (see the README), the bound is a regression guard a
//! little above what is measured today, and says so. Each run is the real 50 s simulation
//! (about 40 ms in an optimised build).

use trms_core::config::Config;
use trms_core::control::LawKind;
use trms_core::indices::Indices;
use trms_core::scenario::{Scenario, ScenarioName};
use trms_core::sim::{build_loop, run_built_loop, run_closed_loop, TickRecord};
use trms_core::Axes;

fn run(name: ScenarioName, law: LawKind) -> (Indices, Vec<TickRecord>) {
    let cfg = Config::default();
    let sc = Scenario::new(name, &cfg.model().unwrap());
    let mut recs = Vec::with_capacity(50_001);
    let s = run_closed_loop(&cfg, &sc, law, sc.duration_s, |r| recs.push(*r)).unwrap();
    assert!(!s.diverged, "{} / {} diverged", name.name(), law.name());
    (s.indices, recs)
}

/// Pitch angle samples with t in [from, to).
fn pitch(recs: &[TickRecord], from: f64, to: f64) -> impl Iterator<Item = f64> + '_ {
    recs.iter()
        .filter(move |r| r.t_s >= from && r.t_s < to)
        .map(|r| r.truth.angle.v)
}

fn mean(it: impl Iterator<Item = f64>) -> f64 {
    let (s, n) = it.fold((0.0, 0usize), |(s, n), x| (s + x, n + 1));
    s / n as f64
}

/// The tracking targets (measured 2026-12-21: square 69.7 + 73.1 = 142.8, sine 0.96 +
/// 35.8 = 36.8): H + V within 1.15x of the optimal-control figures of this model (127.4 and 32.7),
/// yaw at or below the paper's SMDO-SMC, and better than the PID in every cell.
#[test]
fn tracking_meets_the_targets_and_beats_pid_everywhere() {
    let (sq, _) = run(ScenarioName::Square, LawKind::SmdoSmc);
    let (sine, _) = run(ScenarioName::Sine, LawKind::SmdoSmc);
    assert!(sq.error_index.h <= 80.6, "square yaw {}", sq.error_index.h);
    assert!(
        sine.error_index.h <= 2.88,
        "sine yaw {}",
        sine.error_index.h
    );
    let (csq, csine) = (
        sq.error_index.h + sq.error_index.v,
        sine.error_index.h + sine.error_index.v,
    );
    assert!(csq <= 1.15 * 127.4, "square H+V {csq}");
    assert!(csine <= 1.15 * 32.7, "sine H+V {csine}");
    let (psq, _) = run(ScenarioName::Square, LawKind::Pid);
    let (psine, _) = run(ScenarioName::Sine, LawKind::Pid);
    for (ours, pid, cell) in [
        (sq.error_index.h, psq.error_index.h, "square h"),
        (sq.error_index.v, psq.error_index.v, "square v"),
        (sine.error_index.h, psine.error_index.h, "sine h"),
        (sine.error_index.v, psine.error_index.v, "sine v"),
    ] {
        assert!(
            ours < pid,
            "{cell}: smdo-smc {ours} not better than pid {pid}"
        );
    }
}

/// Duty total variation at least 10x below the classical SMC's and no more than the PID's in
/// all four cells (square yaw, the tightest: 0.125 against the PID's 0.134).
#[test]
fn duties_are_ten_times_calmer_than_the_classical_smc_and_no_busier_than_pid() {
    for name in [ScenarioName::Square, ScenarioName::Sine] {
        let (ours, _) = run(name, LawKind::SmdoSmc);
        let (smc, _) = run(name, LawKind::Smc);
        let (pid, _) = run(name, LawKind::Pid);
        for (o, s, p, ax) in [
            (ours.chattering.h, smc.chattering.h, pid.chattering.h, "h"),
            (ours.chattering.v, smc.chattering.v, pid.chattering.v, "v"),
        ] {
            assert!(
                10.0 * o <= s,
                "{} {ax}: smdo-smc {o} vs smc {s}",
                name.name()
            );
            assert!(o <= p, "{} {ax}: smdo-smc {o} vs pid {p}", name.name());
        }
        // And hardly anything above 5 Hz.
        assert!(ours.duty_rms_above_5hz.h < 0.02 && ours.duty_rms_above_5hz.v < 0.02);
    }
}

/// The held-out cases (never scored by the tuner): better than the PID in every cell.
#[test]
fn held_out_cases_beat_pid_in_every_cell() {
    for name in [ScenarioName::Steps, ScenarioName::SineFast] {
        let (ours, _) = run(name, LawKind::SmdoSmc);
        let (pid, _) = run(name, LawKind::Pid);
        assert!(ours.error_index.h < pid.error_index.h, "{} h", name.name());
        assert!(ours.error_index.v < pid.error_index.v, "{} v", name.name());
    }
}

#[test]
fn the_sign_function_baseline_switches_its_virtual_control() {
    // The classical SMC's delta1 jumps by 2K/g1 at every sign change of s; the SMDO-SMC's
    // delta1 is continuous. Count jumps larger than 0.1 N between consecutive ticks.
    let jumps = |recs: &[TickRecord]| {
        recs.windows(2)
            .filter(|w| (w[1].command.delta1.v - w[0].command.delta1.v).abs() > 0.1)
            .count()
    };
    let (_, smc) = run(ScenarioName::Sine, LawKind::Smc);
    let (_, ours) = run(ScenarioName::Sine, LawKind::SmdoSmc);
    assert!(jumps(&smc) > 20, "smc switched only {} times", jumps(&smc));
    assert_eq!(jumps(&ours), 0, "smdo-smc's virtual control jumped");
}

/// The target: back within 0.05 rad, and staying there, within 3.3 s of the fault
/// (2.84 s measured; the physical floor, full duty from the instant of the fault, is 2.84 s).
#[test]
fn loss_of_20_percent_is_rejected() {
    let cfg = Config::default();
    let sc = Scenario::new(ScenarioName::StabilizeLoe, &cfg.model().unwrap());
    let mut recs = Vec::with_capacity(50_001);
    let s = run_closed_loop(&cfg, &sc, LawKind::SmdoSmc, sc.duration_s, |r| {
        recs.push(*r)
    })
    .unwrap();
    assert!(mean(pitch(&recs, 15.0, 20.0).map(f64::abs)) < 0.03);
    let r = s.recovery.expect("a scheduled fault");
    let after = r.recovered_after_s.expect("recovered");
    assert!(
        after <= 3.3,
        "back within 0.05 rad for good only {after} s after the fault"
    );
    let settled = mean(pitch(&recs, 40.0, 50.0).map(f64::abs));
    assert!(settled < 0.03, "mean |pitch| over 40-50 s: {settled}");
}

#[test]
fn loss_of_50_percent_saturates_cleanly_and_recovers() {
    let cfg = Config::default();
    let model = cfg.model().unwrap();
    // Where physics puts the beam with half the main thrust at full duty (about -0.39 rad).
    let physical = model
        .steady_pitch(0.5 * model.thrust(Axes::new(0.0, 1.0)).v)
        .unwrap();
    let (_, recs) = run(ScenarioName::StabilizeLoe50, LawKind::SmdoSmc);
    let all_bounded = recs
        .iter()
        .all(|r| r.truth.angle.v.abs() < 1.2 && r.truth.angle.is_finite());
    assert!(all_bounded, "pitch left +-1.2 rad");
    // During the loss the main rotor sits at full duty (saturated, no chatter off the limit) ...
    let during: Vec<&TickRecord> = recs
        .iter()
        .filter(|r| r.t_s >= 25.0 && r.t_s < 35.0)
        .collect();
    let mean_duty = during.iter().map(|r| r.applied.v).sum::<f64>() / during.len() as f64;
    assert!(mean_duty > 0.97, "mean main duty {mean_duty}");
    // ... and the beam swings about the physical equilibrium (lightly damped: the input has
    // no authority left to damp it).
    let m = mean(pitch(&recs, 28.0, 35.0));
    assert!(
        (m - physical).abs() < 0.05,
        "mean pitch {m} vs physical {physical}"
    );
    // When the loss ends the loop recovers: no wind-up keeps it away from level.
    let settled = mean(pitch(&recs, 45.0, 50.0).map(f64::abs));
    assert!(settled < 0.05, "mean |pitch| over 45-50 s: {settled}");
    let overshoot = pitch(&recs, 35.0, 50.0).fold(0.0, f64::max);
    assert!(
        overshoot < 0.8,
        "overshoot after recovery {overshoot} (0.61 measured)"
    );
}

#[test]
fn experiments_track_from_the_rest_pitch() {
    let (_, recs) = run(ScenarioName::ExpSine, LawKind::SmdoSmc);
    // After the climb from the rest pitch (first 5 s), the 1.57 rad / 0.35 rad sine at
    // 0.05 Hz is tracked to a few hundredths of a radian (0.0016 / 0.053 rms measured).
    let rms = |f: fn(&TickRecord) -> f64| {
        (mean(recs.iter().filter(|r| r.t_s >= 5.0).map(|r| f(r).powi(2)))).sqrt()
    };
    let (yaw, pitch_rms) = (
        rms(|r| r.reference.raw.h - r.truth.angle.h),
        rms(|r| r.reference.raw.v - r.truth.angle.v),
    );
    assert!(yaw < 0.01, "exp-sine yaw rms {yaw}");
    assert!(pitch_rms < 0.08, "exp-sine pitch rms {pitch_rms}");
    assert!(recs.iter().all(|r| r.truth.angle.v.abs() < 1.2));
    let (_, recs) = run(ScenarioName::ExpLoad, LawKind::SmdoSmc);
    // The nose-down load from 25 s is rejected: level again on average.
    let after = mean(
        recs.iter()
            .filter(|r| r.t_s >= 35.0)
            .map(|r| r.truth.angle.v.abs()),
    );
    assert!(after < 0.03, "mean |pitch| after the load: {after}");
}

#[test]
fn ideal_measurement_is_not_worse_on_yaw() {
    let mut cfg = Config::default();
    cfg.sensor.ideal = true;
    let sc = Scenario::new(ScenarioName::Sine, &cfg.model().unwrap());
    let ideal = run_closed_loop(&cfg, &sc, LawKind::SmdoSmc, 50.0, |_| {}).unwrap();
    let (real, _) = run(ScenarioName::Sine, LawKind::SmdoSmc);
    assert!(
        ideal.indices.error_index.h <= real.error_index.h,
        "{} vs {}",
        ideal.indices.error_index.h,
        real.error_index.h
    );
}

#[test]
fn stabilize_is_stabilize_loe_without_its_fault() {
    let (_, plain) = run(ScenarioName::Stabilize, LawKind::SmdoSmc);
    let (_, loe) = run(ScenarioName::StabilizeLoe, LawKind::SmdoSmc);
    // Identical up to the loss (the fault is the only difference) ...
    let before = |r: &&TickRecord| r.t_s < 20.0;
    assert!(plain
        .iter()
        .filter(before)
        .zip(loe.iter().filter(before))
        .all(|(a, b)| a.truth == b.truth && a.applied == b.applied));
    // ... and after it the beam keeps holding level (measured: max 0.046 rad over 20-50 s,
    // the tail of the slow pitch swing the hover's flat thrust map leaves; mean 0.009 rad
    // over 40-50 s).
    let worst = pitch(&plain, 20.0, 50.0).map(f64::abs).fold(0.0, f64::max);
    let settled = mean(pitch(&plain, 40.0, 50.0).map(f64::abs));
    assert!(worst < 0.05, "max |pitch| over 20-50 s: {worst}");
    assert!(settled < 0.03, "mean |pitch| over 40-50 s: {settled}");
}

/// `trms sim` runs the planner's iterations on a worker thread, batch runs keep them inline:
/// the same run tick for tick, bit for bit (records compared through `Debug`, which tells every
/// two different floats apart and prints NaN alike), on a square with its segment changes.
#[test]
fn the_planners_worker_runs_the_same_scenario_bit_for_bit() {
    let cfg = Config::default();
    let sc = Scenario::new(ScenarioName::Square, &cfg.model().unwrap());
    let (mut inline, mut worker) = (Vec::new(), Vec::new());
    run_closed_loop(&cfg, &sc, LawKind::SmdoSmc, 25.0, |r| {
        inline.push(format!("{r:?}"))
    })
    .unwrap();
    let mut built = build_loop(&cfg, &sc, LawKind::SmdoSmc).unwrap();
    built.1.solve_plan_on_worker().unwrap();
    run_built_loop(built, &cfg, &sc, 25.0, |r| worker.push(format!("{r:?}"))).unwrap();
    assert_eq!(inline.len(), 25_001);
    for (k, (a, b)) in inline.iter().zip(&worker).enumerate() {
        assert_eq!(a, b, "tick {k}");
    }
}
