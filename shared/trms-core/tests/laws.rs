//! The control laws against their formulas, with perfect estimates (not closed-loop figures).

use trms_core::control::{ActuatorLimits, Pid, PidConfig, SmdoSmc, SmdoSmcConfig};
use trms_core::model::Model;
use trms_core::observer::Estimate;
use trms_core::plan::PlanSample;
use trms_core::reference::RefSample;
use trms_core::Axes;

fn est(angle: Axes<f64>, rate: Axes<f64>, rotor: Axes<f64>) -> Estimate {
    Estimate {
        angle,
        rate,
        rotor,
        ..Default::default()
    }
}

/// On the plan (estimate = plan state, no disturbance), the SMDO-SMC returns exactly the
/// planned duty: the feed-forward identity of the backstepping.
#[test]
fn on_the_plan_the_law_returns_the_planned_duty() {
    let m = Model::default();
    let mut law =
        SmdoSmc::new(m, ActuatorLimits::default(), SmdoSmcConfig::default(), 1e-3).unwrap();
    let rotor = Axes::new(0.1, 0.8);
    let duty = Axes::new(0.25, 0.9);
    let e = est(Axes::new(0.2, -0.1), Axes::new(0.05, 0.02), rotor);
    let t = m.rotor_time_constant();
    let plan = PlanSample {
        angle: e.angle,
        rate: e.rate,
        accel: Axes::splat(0.0),
        rotor,
        duty,
        thrust: m.thrust(rotor),
        thrust_rate: m.thrust_slope(rotor) * (duty - rotor) / t,
        reaction: Axes::splat(0.0),
        disturbance: Axes::splat(0.0),
        ..Default::default()
    }
    .with_model_terms(&m);
    let r = RefSample {
        raw: e.angle,
        pos: plan.angle,
        vel: plan.rate,
        acc: plan.accel,
    };
    law.reset(&e, &r, Some(&plan));
    for _ in 0..50 {
        let c = law.step(&e, &r, Some(&plan));
        assert!(
            (c.duty.h - duty.h).abs() < 1e-9 && (c.duty.v - duty.v).abs() < 1e-9,
            "{:?}",
            c.duty
        );
        assert!((c.delta1.v - plan.thrust.v).abs() < 1e-12);
    }
}

/// Without a plan the virtual control is eq. 29 with sigma(0) = 0: delta1 = g1^-1 (x1d'' +
/// 2 L e' + L^2 e - f1 + v_eq_hat) at the first step; and with a constant error the integral
/// sliding surface grows by L^2 e per second (its designed dynamics).
#[test]
fn the_virtual_control_is_eq_29_and_sigma_integrates_as_designed() {
    let m = Model::default();
    let cfg = SmdoSmcConfig {
        clip_delta1: false,
        ..SmdoSmcConfig::paper()
    };
    let dt = 1e-3;
    let mut law = SmdoSmc::new(m, ActuatorLimits::default(), cfg, dt).unwrap();
    let e = Estimate {
        disturbance: Axes::new(0.01, -0.02),
        ..est(
            Axes::new(0.0, 0.0),
            Axes::new(0.0, 0.0),
            Axes::new(0.0, 0.8),
        )
    };
    let r = RefSample {
        raw: Axes::new(0.1, 0.05),
        pos: Axes::new(0.1, 0.05),
        vel: Axes::splat(0.0),
        acc: Axes::new(0.3, -0.2),
    };
    law.reset(&e, &r, None);
    let c = law.step(&e, &r, None);
    let lam = cfg.lambda;
    let err = r.pos - e.angle;
    let f1 = m.f1(e.angle, e.rate, e.rotor);
    let want = (r.acc + lam * lam * err - f1 + e.disturbance) / m.g1(0.0);
    assert!((c.delta1.h - want.h).abs() < 1e-9 && (c.delta1.v - want.v).abs() < 1e-9);
    assert!(c.surface.h.abs() < 1e-12, "sigma(0) = {}", c.surface.h);
    // A second of constant error: sigma = L^2 int e.
    let mut last = c;
    for _ in 0..1000 {
        last = law.step(&e, &r, None);
    }
    let grew = last.surface.v;
    let want = lam.v * lam.v * err.v * 1.0;
    assert!(
        (grew - want).abs() < 0.02 * want.abs(),
        "sigma {grew} vs {want}"
    );
}

/// The PID's output: kp e + ki int e + kd (filtered e'), plus the hover duty of the
/// reference pitch.
#[test]
fn the_pid_is_its_formula() {
    let m = Model::default();
    let cfg = PidConfig {
        kd: Axes::splat(0.0),
        gravity_feedforward: false,
        ..PidConfig::default()
    };
    let dt = 1e-3;
    let mut pid = Pid::new(m, ActuatorLimits::default(), cfg, dt);
    let e = est(Axes::splat(0.0), Axes::splat(0.0), Axes::splat(0.0));
    let r = RefSample {
        raw: Axes::new(0.1, 0.2),
        pos: Axes::new(0.1, 0.2),
        ..Default::default()
    };
    pid.reset(&e, &r);
    let mut c = pid.step(&e, &r);
    assert!((c.duty.h - cfg.kp.h * 0.1).abs() < 1e-12);
    for _ in 0..999 {
        c = pid.step(&e, &r);
    }
    // After 1 s: kp e + ki (e * 0.999 s).
    let want = cfg.kp.v * 0.2 + cfg.ki.v * 0.2 * 0.999;
    assert!((c.duty.v - want).abs() < 1e-9, "{} vs {want}", c.duty.v);
}

/// With a plan, the rotors' reaction rates where they depart from the plan's are left out of
/// the rate error at first and answered in full once the departure has lasted several time
/// constants; a beam the plan has lost (angle error at the fade) gets no decoupling.
#[test]
fn the_reactions_fast_kicks_are_left_out_of_the_rate_error() {
    let m = Model::default();
    let on_cfg = SmdoSmcConfig::default();
    assert!(on_cfg.reaction_decoupling_s > 0.0, "on by default");
    let off_cfg = SmdoSmcConfig {
        reaction_decoupling_s: 0.0,
        ..on_cfg
    };
    let law = |cfg| SmdoSmc::new(m, ActuatorLimits::default(), cfg, 1e-3).unwrap();
    let rotor = Axes::new(0.1, 0.8);
    let plan = PlanSample {
        angle: Axes::new(0.1, -0.1),
        rate: Axes::new(0.02, 0.01),
        rotor,
        thrust: m.thrust(rotor),
        ..Default::default()
    }
    .with_model_terms(&m);
    let r = RefSample {
        raw: plan.angle,
        pos: plan.angle,
        vel: plan.rate,
        acc: plan.accel,
    };
    // The tail rotor spins faster than planned: its speed adds to the pitch rate (eq. 4).
    let fast = Axes::new(rotor.h + 0.3, rotor.v);
    let kick = m.reaction_rate(plan.angle.v, fast) - m.reaction_rate(plan.angle.v, rotor);
    assert!(kick.v.abs() > 0.05 && kick.h == 0.0, "{kick:?}");
    let kicked = |angle: Axes<f64>| est(angle, plan.rate + kick, fast);
    let (mut on, mut off) = (law(on_cfg), law(off_cfg));
    let on_plan = est(plan.angle, plan.rate, rotor);
    on.reset(&on_plan, &r, Some(&plan));
    off.reset(&on_plan, &r, Some(&plan));
    let (a, b) = (
        on.step(&kicked(plan.angle), &r, Some(&plan)),
        off.step(&kicked(plan.angle), &r, Some(&plan)),
    );
    assert!((b.surface.v + kick.v).abs() < 1e-12, "{:?}", b.surface);
    assert!(a.surface.v.abs() < 1e-3 * kick.v.abs(), "{:?}", a.surface);
    // Five time constants on, the departure is answered (within e^-5).
    let ticks = (5.0 * on_cfg.reaction_decoupling_s / 1e-3) as usize;
    let (mut a, mut b) = (a, b);
    for _ in 0..ticks {
        a = on.step(&kicked(plan.angle), &r, Some(&plan));
        b = off.step(&kicked(plan.angle), &r, Some(&plan));
    }
    assert!(
        (a.surface.v - b.surface.v).abs() < 0.01 * kick.v.abs(),
        "{:?} vs {:?}",
        a.surface,
        b.surface
    );
    // A beam the plan has lost by the fade angle: no decoupling at all.
    let (mut on, mut off) = (law(on_cfg), law(off_cfg));
    on.reset(&on_plan, &r, Some(&plan));
    off.reset(&on_plan, &r, Some(&plan));
    let lost = plan.angle - Axes::new(0.0, on_cfg.reaction_decoupling_fade_rad);
    let (a, b) = (
        on.step(&kicked(lost), &r, Some(&plan)),
        off.step(&kicked(lost), &r, Some(&plan)),
    );
    assert_eq!(a.surface, b.surface);
    assert_eq!(a.duty, b.duty);
    // Halfway to the fade angle: half the kick is left out.
    let (mut on, mut off) = (law(on_cfg), law(off_cfg));
    on.reset(&on_plan, &r, Some(&plan));
    off.reset(&on_plan, &r, Some(&plan));
    let half = plan.angle - Axes::new(0.0, on_cfg.reaction_decoupling_fade_rad / 2.0);
    let (a, b) = (
        on.step(&kicked(half), &r, Some(&plan)),
        off.step(&kicked(half), &r, Some(&plan)),
    );
    let left_out = a.surface.v - b.surface.v;
    assert!(
        (left_out - 0.5 * kick.v).abs() < 1e-3 * kick.v.abs(),
        "{left_out} vs half of {}",
        kick.v
    );
    // A reset amid a departure takes it as the slow part: no kick is left out, and the
    // surface starts at zero (bumpless), as without the decoupling.
    let mut on = law(on_cfg);
    on.reset(&kicked(plan.angle), &r, Some(&plan));
    let a = on.step(&kicked(plan.angle), &r, Some(&plan));
    assert!(a.surface.v.abs() < 1e-3 * kick.v.abs(), "{:?}", a.surface);
    // Without a plan there is nothing to depart from: the law is the one without it.
    let (mut on, mut off) = (law(on_cfg), law(off_cfg));
    on.reset(&on_plan, &r, None);
    off.reset(&on_plan, &r, None);
    let (a, b) = (
        on.step(&kicked(plan.angle), &r, None),
        off.step(&kicked(plan.angle), &r, None),
    );
    assert_eq!((a.surface, a.duty), (b.surface, b.duty));
}
