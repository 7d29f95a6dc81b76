//! The feed-forward through the rotor lag: a model-predictive plan of the whole state and the
//! duty, which the SMDO-SMC takes as its reference and feed-forward.
//!
//! The feedback laws cannot anticipate the seconds the main rotor needs (T_mr = 1.43 s, and
//! near hover its thrust rises by at most ~0.05 N/s). The planner can: it runs the controller's
//! model of the rig (the full coupled momentum form, rotor reactions included) forward from
//! where the rig was when the run (or the current reference segment) started, under duties it
//! chooses by optimal control over a 4 s horizon (see [`solve`]): the sampled error index with
//! a total-variation price on the duty, within the duty limits. The plan knows the current
//! segment of the reference only (a hold's level, or the sine), never the next.
//!
//! Timing, all decided by the tick count alone (so the multi-process stack reproduces the
//! simulation bit for bit): the plan advances one tick per tick. Its duty is linear within
//! blocks of `block_s`; during each block one real-time iteration runs, optimising the knots
//! that follow the block, and its result is adopted at the block's end. The iteration runs
//! either one unit per tick on the caller's thread (fixed, bounded work: see [`solve`]) or
//! whole on a worker thread (see [`runner`]); the plan is the same bit for bit. A new segment
//! restarts the block clock: its first block ramps to the new level's hover duty while the
//! first iteration for it runs. No clock, no allocation, no lock.

pub mod qp;
pub mod runner;
pub mod solve;

use crate::axes::Axes;
use crate::control::{ActuatorLimits, ThrustMap};
use crate::model::{Model, Point, RateState};
use crate::reference::Segment;
use runner::{SolveRunner, Worker};
use serde::{Deserialize, Serialize};
use solve::{duty_at, shift, Load, Weights, KNOTS, NK, SETUP_UNITS};

/// Least cos(pitch) the pitch disturbance is divided by when taken as a balance error (the
/// actuator's own floor under cos(pitch), `actuator.cos_pitch_min`, is the same).
const COS_FLOOR: f64 = 0.2;

/// The `[plan]` section.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PlanConfig {
    /// Plan through the rotor lag and feed the plan forward (SMDO-SMC only); off: the paper's
    /// law on the prefiltered reference.
    pub enabled: bool,
    /// Length of a duty block (one optimisation per block), s: a whole number of control
    /// periods, at least as many as one iteration has units.
    pub block_s: f64,
    /// Weight of each axis' absolute angle error.
    pub angle_weight: Axes<f64>,
    /// Price of duty variation per axis (per unit of total variation) in a plan that the
    /// reference began (the start, a new segment): a manoeuvre, planned smooth.
    pub duty_rate_weight: Axes<f64>,
    /// The price in a plan begun from the rig's state because it had left the last one (a
    /// disturbance, a loss of thrust), until that plan is back within `resync_threshold_rad`
    /// of the reference: a recovery may use every rotor at once, e.g. the tail rotor's
    /// reaction to lift the beam while the main rotor is saturated.
    pub recovery_duty_rate_weight: Axes<f64>,
    /// Errors below this are weighted as if this large, rad.
    pub angle_floor_rad: f64,
    /// Duty steps below this are priced as if this large.
    pub duty_floor: f64,
    /// Projected Newton iterations of each QP.
    pub qp_iterations: u32,
    /// Gauss-Newton steps of the optimisation per block, each from the knots the last one
    /// found, once a plan has settled: one is a real-time iteration.
    pub gauss_newton_steps: u32,
    /// Gauss-Newton steps per block during a new plan's first `new_plan_s` (the start, a new
    /// reference segment, a new start from the rig's state): its first plans are far from
    /// their optimum, and a second step there takes the overshoot out of a square's steps, at
    /// that many times the worker's work for those blocks only.
    pub new_plan_steps: u32,
    /// How long a plan counts as new, s.
    pub new_plan_s: f64,
    /// Put the SMDO's disturbance estimate into the plan's model over the horizon (in yaw a
    /// constant torque, in pitch a balance error that gravity scales by cos(pitch)): the
    /// plan then re-plans around what the model misses, e.g. a lost share of thrust, instead
    /// of leaving all of it to the feedback (offset-free MPC).
    pub use_disturbance_estimate: bool,
    /// A new plan starts from the rig's estimated state when it has left the plan by more
    /// than this on either axis, rad (0: never): the plan then describes the recovery the
    /// rig can make (a lost share of thrust, a push), not where it should have been. Too
    /// small and a mis-modelled rig (a truth whose balance the model gets wrong) leaves every
    /// plan within its hold-off, and the new starts lock into a swing of their own.
    pub resync_threshold_rad: f64,
    /// Least time between two such new starts, s.
    pub resync_holdoff_s: f64,
}

impl Default for PlanConfig {
    fn default() -> Self {
        Self {
            enabled: true,
            block_s: 0.1,
            angle_weight: Axes::new(4.0, 1.0),
            // Yaw: the smallest power of two at which the training square's yaw duty varies
            // less than the PID's (docs/control.md, "Chattering").
            duty_rate_weight: Axes::new(128.0, 10.0),
            recovery_duty_rate_weight: Axes::new(4.0, 10.0),
            angle_floor_rad: 0.02,
            duty_floor: 0.05,
            qp_iterations: 8,
            gauss_newton_steps: 1,
            new_plan_steps: 2,
            new_plan_s: 1.0,
            use_disturbance_estimate: true,
            resync_threshold_rad: 0.15,
            resync_holdoff_s: 1.0,
        }
    }
}

impl PlanConfig {
    /// Units of work of one iteration: one per tick, so a block needs at least this many.
    pub fn units(&self) -> usize {
        self.gauss_newton_steps.max(self.new_plan_steps) as usize
            * (SETUP_UNITS + self.qp_iterations as usize)
    }
}

/// The plan at one tick.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct PlanSample {
    pub angle: Axes<f64>,
    pub rate: Axes<f64>,
    /// Angular acceleration, rad/s^2 (the whole model's, rotor reactions included).
    pub accel: Axes<f64>,
    /// Filtered rotor inputs x3, duty.
    pub rotor: Axes<f64>,
    /// The planned duty of this tick.
    pub duty: Axes<f64>,
    /// `rho1(x3)` and its time derivative along the plan, N and N/s.
    pub thrust: Axes<f64>,
    pub thrust_rate: Axes<f64>,
    /// The rotor reaction accelerations along the plan (part of `accel` outside the control
    /// model's `f1 + g1 rho1`), rad/s^2.
    pub reaction: Axes<f64>,
    /// The disturbance acceleration the plan's model includes (zero unless it uses the
    /// estimate), rad/s^2.
    pub disturbance: Axes<f64>,
    /// The model's terms at the plan's pitch and rotors that the law needs as well, computed
    /// with the rest of the plan (each is a sine and cosine): `cos(pitch)`, the inertias
    /// `(J_h, J_v)` in kg m^2, and the rotors' share of the rates
    /// ([`Model::reaction_rate`]), rad/s. [`PlanSample::with_model_terms`] fills them in for
    /// a plan made by hand.
    pub cos_pitch: f64,
    pub inertia: Axes<f64>,
    pub reaction_rate: Axes<f64>,
    /// The rotors' thrust gain the plan's model assumed, less 1 (zero: the model's own;
    /// [`crate::adapt`]): the law's feedback divides by the same gain.
    pub thrust_excess: Axes<f64>,
}

impl PlanSample {
    /// The sample with its model terms (`cos_pitch`, `inertia`, `reaction_rate`) computed by
    /// `model` from its angle and rotors, as the planner computes them.
    pub fn with_model_terms(self, model: &Model) -> Self {
        let pt = model.point(self.angle.v, self.rotor);
        self.with_point(model, &pt)
    }

    fn with_point(self, model: &Model, pt: &Point) -> Self {
        Self {
            cos_pitch: pt.cos_pitch(),
            inertia: Axes::new(pt.j_h(), model.j_v),
            reaction_rate: model.reaction_rate_at(pt),
            ..self
        }
    }
}

/// The planner of one loop.
#[derive(Debug)]
pub struct Planner {
    model: Model,
    map: ThrustMap,
    weights: Weights,
    dt: f64,
    block_ticks: u64,
    /// Plan state (momentum form) at tick `next_k`.
    x: [f64; 6],
    next_k: u64,
    /// The block now running: its first tick and duty ramp.
    block_k: u64,
    u_cur: Axes<f64>,
    u_next: Axes<f64>,
    /// Knots after the block (see [`solve`]).
    z: [Axes<f64>; NK],
    segment_index: u64,
    segment: Segment,
    /// The disturbance the plan's model includes (see `use_disturbance_estimate`), as
    /// [`solve::plan_inputs`] takes it: the yaw torque, N m, and the pitch torque at level.
    load: Load,
    use_disturbance: bool,
    /// The thrust gain is estimated ([`Planner::with_estimated_thrust_gain`]): a new plan
    /// starts at the duty that holds its model still under its load and gain.
    hover_under_load: bool,
    resync_threshold_rad: f64,
    resync_holdoff_ticks: u64,
    /// Tick of the last (re)start from the rig's state.
    last_start_k: u64,
    /// The plan in force began from the rig's state, not from the reference (see
    /// [`PlanConfig::recovery_duty_rate_weight`]).
    recovering: bool,
    /// Where the plan was last new (see [`PlanConfig::new_plan_s`]), and for how long.
    new_plan_k: u64,
    new_plan_ticks: u64,
    /// The plan's angles at the last tick sampled.
    last_angle: Axes<f64>,
    solve: SolveRunner,
    started: bool,
}

impl Planner {
    pub fn new(model: Model, limits: ActuatorLimits, cfg: &PlanConfig, dt: f64) -> Self {
        let block_ticks = (cfg.block_s / dt).round().max(1.0) as u64;
        // Validated with the configuration: a block has a tick for each unit, so an inline
        // iteration is always finished when its block ends, as a worker's is (see `runner`).
        debug_assert!(
            block_ticks as usize >= cfg.units(),
            "plan.block_s too short"
        );
        Self {
            map: ThrustMap::new(model, limits),
            weights: Weights {
                angle: cfg.angle_weight,
                duty_rate: cfg.duty_rate_weight,
                recovery_duty_rate: cfg.recovery_duty_rate_weight,
                angle_floor_rad: cfg.angle_floor_rad,
                duty_floor: cfg.duty_floor,
                duty_min: limits.duty_min,
                duty_max: limits.duty_max,
                qp_iterations: cfg.qp_iterations as usize,
                gauss_newton_steps: cfg.gauss_newton_steps as usize,
                new_plan_steps: cfg.new_plan_steps as usize,
            },
            model,
            dt,
            block_ticks,
            x: [0.0; 6],
            next_k: 0,
            block_k: 0,
            u_cur: Axes::splat(0.0),
            u_next: Axes::splat(0.0),
            z: [Axes::splat(0.0); NK],
            segment_index: 0,
            segment: Segment::Hold {
                level_rad: Axes::splat(0.0),
            },
            load: Load::NONE,
            use_disturbance: cfg.use_disturbance_estimate,
            hover_under_load: false,
            resync_threshold_rad: cfg.resync_threshold_rad,
            resync_holdoff_ticks: (cfg.resync_holdoff_s / dt).round() as u64,
            last_start_k: 0,
            recovering: false,
            new_plan_k: 0,
            new_plan_ticks: (cfg.new_plan_s / dt).round() as u64,
            last_angle: Axes::splat(0.0),
            solve: SolveRunner::inline(block_ticks as f64 * dt),
            started: false,
        }
    }

    /// The planner of a controller that estimates the thrust gain ([`crate::adapt`]): new
    /// plans start at the hover duty of the plan's own load and gain. Without the gain the
    /// load would carry a lost share of thrust too (a loss of effectiveness), and the hover
    /// duty would saturate: stabilize-loe took 5.79 s instead of 2.81 s.
    pub fn with_estimated_thrust_gain(mut self) -> Self {
        self.hover_under_load = true;
        self
    }

    /// Runs the optimisation's iterations on a worker thread of their own instead of one unit
    /// per tick on the caller's: the same plan bit for bit, at a fraction of the per-tick
    /// cost (see [`runner`]). Spawn it before the loop thread turns real-time: the worker
    /// inherits the caller's scheduling.
    pub fn solve_on_worker(&mut self) -> std::io::Result<()> {
        if let SolveRunner::Inline(solve) = &self.solve {
            // The iteration in progress moves over and continues where it was.
            let worker = Worker::spawn((**solve).clone(), self.model, self.weights)?;
            self.solve = SolveRunner::Worker(worker);
        }
        Ok(())
    }

    /// Wakes the worker for the iteration the last tick handed it, if any (see
    /// [`SolveRunner::wake`]): call it once the tick's output is out.
    #[inline]
    pub fn after_output(&mut self) {
        self.solve.wake();
    }

    fn block_s(&self) -> f64 {
        self.block_ticks as f64 * self.dt
    }

    /// Forgets the plan: the next [`Planner::sample`] starts one from its estimate.
    pub fn restart(&mut self) {
        self.started = false;
    }

    /// Starts the plan at tick `k` from the rig's estimated state, duty `duty` applied now.
    pub fn reset(&mut self, k: u64, state: &RateState, duty: Axes<f64>, segment: (u64, Segment)) {
        // Everything a fresh planner would have: a restarted controller (after a gap) must
        // plan exactly as a new process does, or a replay of the run could not follow it.
        self.load = Load::NONE;
        self.solve.clear(self.block_s());
        self.x = self.model.momentum_state(state).to_array();
        self.next_k = k;
        self.u_next = self.limits_clamp(duty);
        self.segment_index = segment.0;
        self.segment = segment.1;
        self.last_start_k = k;
        self.last_angle = state.angle;
        self.recovering = false;
        self.new_block(k);
        self.started = true;
    }

    /// Starts a new plan at tick `k` from the rig's estimated `state` if the rig has left the
    /// plan by more than the configured threshold (and the last start is the hold-off ago);
    /// the planned duty carries on from where it is. Returns whether it did.
    pub fn resync_if_left(&mut self, k: u64, state: &RateState) -> bool {
        let off = (self.last_angle - state.angle).map(f64::abs);
        let left = self.resync_threshold_rad > 0.0
            && (off.h > self.resync_threshold_rad || off.v > self.resync_threshold_rad)
            && k >= self.last_start_k + self.resync_holdoff_ticks
            && self.next_k == k;
        if left {
            self.x = self.model.momentum_state(state).to_array();
            self.u_next = self.duty_at_tick(k);
            self.last_start_k = k;
            self.recovering = true;
            self.new_block(k);
        }
        left
    }

    pub fn is_started(&self) -> bool {
        self.started
    }

    /// The plan at tick `k` within `segment` (the reference's segment in force at `k`), with
    /// `disturbance` the acceleration the model misses, as estimated now (rad/s^2; used when
    /// configured), and `thrust_scale` the rotors' thrust over the model's as estimated now
    /// ([`crate::adapt`]; 1 without the estimate). Ticks come in order; missed ticks are
    /// stepped through, so the plan never depends on timing.
    #[inline]
    pub fn sample(
        &mut self,
        k: u64,
        segment: impl Fn(u64) -> (u64, Segment),
        disturbance: Axes<f64>,
        thrust_scale: Axes<f64>,
    ) -> PlanSample {
        if thrust_scale.is_finite() && thrust_scale.h > 0.0 && thrust_scale.v > 0.0 {
            self.load.thrust_scale = thrust_scale;
        }
        // The model's terms at the plan's state once, for the disturbance, the output and the
        // next step (block and segment boundaries leave the state as it is).
        let mut pt = self.model.point_of(&self.x);
        if self.use_disturbance && disturbance.is_finite() {
            // Estimated at the plan's pitch; in pitch taken as a balance error, which gravity
            // scales by the cosine (a constant torque held over the horizon had the plan
            // predict a tail-heavy beam's swing to 1-2 rad wrong: `trms robust`,
            // docs/control.md). The floor keeps a beam near vertical from inflating it.
            let torque = disturbance * Axes::new(pt.j_h(), self.model.j_v);
            self.load.torque = Axes::new(torque.h, torque.v / pt.cos_pitch().max(COS_FLOOR));
        }
        while self.next_k < k {
            // Catching up: the ticks without output.
            self.boundaries(segment(self.next_k));
            self.tick_after_sample(&pt);
            pt = self.model.point_of(&self.x);
        }
        self.boundaries(segment(k));
        let out = self.output(k, &pt);
        self.last_angle = out.angle;
        if self.next_k == k {
            self.tick_after_sample(&pt);
        }
        out
    }

    /// Handles block and segment boundaries at `next_k`.
    fn boundaries(&mut self, segment: (u64, Segment)) {
        let k = self.next_k;
        if segment.0 != self.segment_index || segment.1 != self.segment {
            self.u_next = self.duty_at_tick(k);
            self.segment_index = segment.0;
            self.segment = segment.1;
            self.recovering = false;
            self.new_block(k);
        } else if k == self.block_k + self.block_ticks {
            self.adopt(k);
        }
    }

    /// One unit of the running iteration, then the plan state one tick on; `pt` is the
    /// model's point at the plan's state.
    fn tick_after_sample(&mut self, pt: &Point) {
        let k = self.next_k;
        self.solve.tick(&self.model, &self.weights);
        let ramp = (self.duty_at_tick(k), self.duty_at_tick(k + 1));
        self.x = solve::step_tick_at(&self.model, &self.x, pt, ramp, self.load, self.dt);
        self.next_k = k + 1;
    }

    /// Duty at tick `k` within the running block (linear from `u_cur` to `u_next`).
    #[inline]
    fn duty_at_tick(&self, k: u64) -> Axes<f64> {
        let a = (k - self.block_k) as f64 / self.block_ticks as f64;
        self.u_cur + (self.u_next - self.u_cur) * a.min(1.0)
    }

    /// A block ends: its iteration's knots become the plan.
    fn adopt(&mut self, k: u64) {
        let z = self.solve.finish().unwrap_or(self.z);
        self.u_cur = self.u_next;
        self.u_next = duty_at(1, self.u_cur, &z);
        self.z = shift(self.u_cur, &z);
        self.block_k = k;
        // A recovery ends when its plan is back at the reference: what follows is tracking.
        let r = self.segment.at(k as f64 * self.dt);
        let back = (self.x[0] - r.h).abs() <= self.resync_threshold_rad
            && (self.x[1] - r.v).abs() <= self.resync_threshold_rad;
        self.recovering &= !back;
        self.begin_iteration(k);
    }

    /// A new segment (or the start): the block clock restarts at `k`, this first block ramps
    /// from the duty now to the new level's hover duty, and the knots start there too.
    fn new_block(&mut self, k: u64) {
        self.new_plan_k = k;
        self.u_cur = self.u_next;
        self.block_k = k;
        let t_end = (k + self.block_ticks) as f64 * self.dt;
        let hover = self.hover_duty(self.segment.at(t_end));
        self.u_next = hover;
        self.z = [hover; NK];
        self.begin_iteration(k);
    }

    fn begin_iteration(&mut self, k: u64) {
        let t0 = (k + self.block_ticks) as f64 * self.dt;
        let (x, ramp, z, segment, load) = (
            self.x,
            (self.u_cur, self.u_next),
            self.z,
            (t0, self.segment),
            self.load,
        );
        let (new_plan, recovery) = (k - self.new_plan_k < self.new_plan_ticks, self.recovering);
        self.solve
            .begin(|s| s.begin(x, ramp, z, segment, (load, new_plan, recovery)));
    }

    /// The duties that hold the plan's model still at `angle`, tail off: the main rotor's
    /// thrust that balances gravity and, with the thrust gain estimated, the plan's load at
    /// the plan's gain. Where a
    /// new plan's first block ramps to and its knots start: a rig that rests level near zero
    /// thrust (a tail-heavy truth) had every new plan ramp toward the model's 0.8 first
    /// (`trms robust`, docs/control.md).
    fn hover_duty(&self, angle: Axes<f64>) -> Axes<f64> {
        if !self.hover_under_load {
            return Axes::new(0.0, self.map.hover_duty(angle.v));
        }
        let load = self.load.torque.v * angle.v.cos() / self.model.p.l_m;
        let thrust = (self.model.hover_thrust(angle.v) - load) / self.load.thrust_scale.v;
        Axes::new(0.0, self.map.inverse(Axes::new(0.0, thrust)).v)
    }

    fn limits_clamp(&self, u: Axes<f64>) -> Axes<f64> {
        self.map
            .limits
            .clamp(u.map(|x| if x.is_finite() { x } else { 0.0 }))
    }

    /// The plan at tick `k`, from the model's point `pt` at the plan's state.
    fn output(&self, k: u64, pt: &Point) -> PlanSample {
        let m = &self.model;
        let st = m.rate_state_at(&crate::model::MomentumState::from_array(&self.x), pt);
        let duty = self.duty_at_tick(k);
        let inp = solve::plan_inputs(duty, self.load);
        let load = inp.load_at(st.angle.v);
        let slope = m.thrust_slope_at(pt);
        let terms = m.acceleration_terms_at(&st, duty, pt);
        PlanSample {
            angle: st.angle,
            rate: st.rate,
            accel: terms.total(inp.thrust_scale, load),
            rotor: st.rotor,
            duty,
            thrust: terms.thrust,
            thrust_rate: slope * (duty - st.rotor) / m.rotor_time_constant(),
            reaction: terms.reaction,
            disturbance: load / terms.inertia,
            thrust_excess: inp.thrust_scale - Axes::splat(1.0),
            ..Default::default()
        }
        .with_point(m, pt)
    }
}

/// Compile-time check that the knots fit the horizon the solver assumes.
const _: () = assert!(KNOTS[NK - 1] == solve::BLOCKS);

#[cfg(test)]
mod tests {
    use super::*;

    /// The model's own thrust gain.
    const ONE: Axes<f64> = Axes::new(1.0, 1.0);
    use crate::reference::Shape;

    fn planner() -> Planner {
        Planner::new(
            Model::default(),
            ActuatorLimits::default(),
            &PlanConfig::default(),
            1e-3,
        )
    }

    /// The hover duty holds the plan's own model still: under its load and thrust gain, the
    /// beam at rest there does not accelerate (and without either it is the map's).
    #[test]
    fn the_hover_duty_balances_the_plans_load_and_gain() {
        let mut p = planner().with_estimated_thrust_gain();
        let pitch = 0.15;
        assert_eq!(
            p.hover_duty(Axes::new(0.0, pitch)).v,
            p.map.hover_duty(pitch)
        );
        for (torque, scale) in [(-0.01, 1.0), (0.03, 1.0), (0.0, 0.9), (-0.02, 1.25)] {
            p.load = Load {
                torque: Axes::new(0.0, torque),
                thrust_scale: Axes::new(1.0, scale),
            };
            let u = p.hover_duty(Axes::new(0.0, pitch));
            let rest = RateState {
                angle: Axes::new(0.0, pitch),
                rate: Axes::splat(0.0),
                rotor: u,
            };
            let x = p.model.momentum_state(&rest).to_array();
            let d = p.model.derivative(&x, &solve::plan_inputs(u, p.load));
            assert!(
                d[3].abs() < 1e-9,
                "load {torque}, gain {scale}: dH_v/dt {}",
                d[3]
            );
            assert!(u.v > -1.0 && u.v < 1.0, "{u:?}");
        }
    }

    /// Runs a plan over a shape from `x0`; returns the samples.
    fn run(shape: Shape, x0: RateState, seconds: f64) -> Vec<PlanSample> {
        let mut p = planner();
        let dt = 1e-3;
        let seg = |k: u64| shape.segment(k as f64 * dt);
        p.reset(0, &x0, Axes::splat(0.0), seg(0));
        (0..=(seconds / dt) as u64)
            .map(|k| p.sample(k, seg, Axes::splat(0.0), ONE))
            .collect()
    }

    /// A square wave's segments at 1 kHz, and two planners started on it at rest at `pitch`.
    fn twin_planners_on_a_square(
        freq_hz: f64,
        amp_rad: Axes<f64>,
        pitch: f64,
    ) -> (
        impl Fn(u64) -> (u64, Segment) + Copy,
        Planner,
        Planner,
        RateState,
    ) {
        let shape = Shape::Square { freq_hz, amp_rad };
        let seg = move |k: u64| shape.segment(k as f64 * 1e-3);
        let x0 = RateState {
            angle: Axes::new(0.0, pitch),
            ..Default::default()
        };
        let (mut a, mut b) = (planner(), planner());
        a.reset(0, &x0, Axes::splat(0.0), seg(0));
        b.reset(0, &x0, Axes::splat(0.0), seg(0));
        (seg, a, b, x0)
    }

    #[test]
    fn the_block_holds_an_iteration() {
        let c = PlanConfig::default();
        assert!(c.units() as f64 <= c.block_s / 1e-3, "{} units", c.units());
    }

    /// From the paper's start (pitch -0.5, rotors at rest) to a hold at (0.5, 0.2): the plan
    /// gets there, stays within the duty limits, and its duty and state are consistent.
    #[test]
    fn a_plan_reaches_a_hold_within_the_limits() {
        let shape = Shape::Constant {
            value_rad: Axes::new(0.5, 0.2),
        };
        let x0 = RateState {
            angle: Axes::new(0.0, -0.5),
            ..Default::default()
        };
        let s = run(shape, x0, 15.0);
        let lim = ActuatorLimits::default();
        assert!(s.iter().all(|p| p.duty.h >= lim.duty_min.h - 1e-12
            && p.duty.h <= lim.duty_max.h + 1e-12
            && p.duty.v >= lim.duty_min.v - 1e-12
            && p.duty.v <= lim.duty_max.v + 1e-12));
        let last = s.last().unwrap();
        assert!(
            (last.angle.h - 0.5).abs() < 0.01 && (last.angle.v - 0.2).abs() < 0.01,
            "{last:?}"
        );
        // The plan's rotor state follows its duty through the rotor lag.
        let t = Model::default().rotor_time_constant();
        for w in s.windows(2).skip(1000).step_by(997) {
            let d = (w[1].rotor - w[0].rotor) / 1e-3;
            let want = (w[0].duty - w[0].rotor) / t;
            assert!((d.v - want.v).abs() < 0.01 && (d.h - want.h).abs() < 0.02);
        }
        // Its acceleration is the derivative of its rate.
        for w in s.windows(2).step_by(1001) {
            let d = (w[1].rate - w[0].rate) / 1e-3;
            assert!(
                (d.v - w[0].accel.v).abs() < 0.02,
                "{d:?} vs {:?}",
                w[0].accel
            );
        }
    }

    /// The worker thread plans bit for bit as the loop thread does, also when it takes over
    /// an iteration in progress, through segment changes and a gap, and also when the loop
    /// does not wake it after its output (from tick 7000: the loop's wait for the worker
    /// then wakes it).
    #[test]
    fn a_worker_plans_the_same_bit_for_bit() {
        let (seg, mut inline, mut worker, x0) =
            twin_planners_on_a_square(0.25, Axes::new(0.4, 0.15), -0.4);
        // The SMDO's estimate enters the plan's model; a gap holds the last one.
        let d = Axes::new(0.01, -0.02);
        for k in 0..9000 {
            if k == 1234 {
                // Mid-block, mid-iteration.
                worker.solve_on_worker().unwrap();
                assert!(matches!(worker.solve, SolveRunner::Worker(_)));
            }
            // Both miss the same ticks: a gap is stepped through.
            if !(5000..5300).contains(&k) {
                assert_eq!(
                    inline.sample(k, seg, d, ONE),
                    worker.sample(k, seg, d, ONE),
                    "tick {k}"
                );
                if k < 7000 {
                    worker.after_output();
                }
            }
        }
        // A reset (a restarted controller) on the worker as on the loop.
        inline.reset(9000, &x0, Axes::new(0.1, 0.5), seg(9000));
        worker.reset(9000, &x0, Axes::new(0.1, 0.5), seg(9000));
        for k in 9000..11000 {
            assert_eq!(
                inline.sample(k, seg, d, ONE),
                worker.sample(k, seg, d, ONE),
                "tick {k}"
            );
            worker.after_output();
        }
    }

    /// Two Gauss-Newton steps a block: the worker still plans bit for bit as the loop thread
    /// does, and the plan's own error index over a square (the sum of |angle - reference| at
    /// the block boundaries, what the optimisation minimises) is lower than with one step.
    #[test]
    fn a_second_gauss_newton_step_plans_closer_the_same_on_the_worker() {
        let shape = Shape::Square {
            freq_hz: 0.1,
            amp_rad: Axes::new(0.5, 0.2),
        };
        let dt = 1e-3;
        let seg = |k: u64| shape.segment(k as f64 * dt);
        let x0 = RateState {
            angle: Axes::new(0.0, -0.4),
            ..Default::default()
        };
        let with_steps = |steps: u32| {
            let cfg = PlanConfig {
                gauss_newton_steps: steps,
                new_plan_steps: steps,
                ..PlanConfig::default()
            };
            assert!(
                cfg.units() <= 100,
                "{} units in a 100-tick block",
                cfg.units()
            );
            Planner::new(Model::default(), ActuatorLimits::default(), &cfg, dt)
        };
        let (mut one, mut inline, mut worker) = (with_steps(1), with_steps(2), with_steps(2));
        worker.solve_on_worker().unwrap();
        let (mut err_one, mut err_two) = (0.0, 0.0);
        for p in [&mut one, &mut inline, &mut worker] {
            p.reset(0, &x0, Axes::splat(0.0), seg(0));
        }
        let d = Axes::splat(0.0);
        for k in 0..20_000 {
            let (a, b, c) = (
                one.sample(k, seg, d, ONE),
                inline.sample(k, seg, d, ONE),
                worker.sample(k, seg, d, ONE),
            );
            worker.after_output();
            assert_eq!(b, c, "tick {k}");
            if k % 100 == 0 {
                let r = seg(k).1.at(k as f64 * dt);
                let e = |s: &PlanSample| 4.0 * (s.angle.h - r.h).abs() + (s.angle.v - r.v).abs();
                (err_one, err_two) = (err_one + e(&a), err_two + e(&b));
            }
        }
        assert!(
            err_two < 0.97 * err_one,
            "weighted error index: one step {err_one:.2}, two steps {err_two:.2}"
        );
    }

    /// The constant reference of the plan-variant tests: (0.5, 0.2) rad.
    fn hold() -> Shape {
        Shape::Constant {
            value_rad: Axes::new(0.5, 0.2),
        }
    }

    /// A planner with `cfg` started on [`hold`] at tick 0, from pitch -0.4 rad at rest.
    fn started_on_hold(cfg: &PlanConfig) -> Planner {
        let x0 = RateState {
            angle: Axes::new(0.0, -0.4),
            ..Default::default()
        };
        let mut p = Planner::new(Model::default(), ActuatorLimits::default(), cfg, 1e-3);
        p.reset(0, &x0, Axes::splat(0.0), hold().segment(0.0));
        p
    }

    /// `new_plan_s`: a plan takes `new_plan_steps` only while it is new. With 0 s it is the
    /// one-step plan bit for bit; with 1 s it differs once the first iteration is adopted.
    #[test]
    fn new_plan_steps_apply_to_a_new_plan_only() {
        let shape = hold();
        let seg = |k: u64| shape.segment(k as f64 * 1e-3);
        let planner = |steps: u32, new_s: f64| {
            started_on_hold(&PlanConfig {
                new_plan_steps: steps,
                new_plan_s: new_s,
                ..PlanConfig::default()
            })
        };
        let d = Axes::splat(0.0);
        let (mut one, mut never, mut new) = (planner(1, 1.0), planner(2, 0.0), planner(2, 1.0));
        let mut first_difference = None;
        for k in 0..3000 {
            let (a, b, c) = (
                one.sample(k, seg, d, ONE),
                never.sample(k, seg, d, ONE),
                new.sample(k, seg, d, ONE),
            );
            assert_eq!(a, b, "tick {k}");
            if a != c && first_difference.is_none() {
                first_difference = Some(k);
            }
        }
        // The first block is the ramp to the hover duty, the same for all; the first
        // iteration's knots shape the duty from the tick after its end.
        assert_eq!(first_difference, Some(101));
    }

    /// A plan begun from the rig's state (a resync) is priced by the recovery weight, a plan
    /// the reference began by the manoeuvre weight: two planners that differ in the recovery
    /// weight alone plan the same until the rig leaves the plan, and differently after.
    #[test]
    fn a_recovery_is_priced_by_the_recovery_weight() {
        let shape = hold();
        let seg = |k: u64| shape.segment(k as f64 * 1e-3);
        let planner = |recovery_h: f64| {
            started_on_hold(&PlanConfig {
                duty_rate_weight: Axes::new(128.0, 10.0),
                recovery_duty_rate_weight: Axes::new(recovery_h, 10.0),
                ..PlanConfig::default()
            })
        };
        let d = Axes::splat(0.0);
        let (mut light, mut heavy) = (planner(4.0), planner(128.0));
        for k in 0..1500 {
            assert_eq!(
                light.sample(k, seg, d, ONE),
                heavy.sample(k, seg, d, ONE),
                "tick {k}"
            );
        }
        // A push: the rig is 0.2 rad off the plan in yaw, away from the reference.
        let pushed = |p: &Planner| RateState {
            angle: p.last_angle - Axes::new(0.2, 0.0),
            ..Default::default()
        };
        let (lp, hp) = (pushed(&light), pushed(&heavy));
        assert!(light.resync_if_left(1500, &lp) && heavy.resync_if_left(1500, &hp));
        // The worker plans the recovery as the loop thread does.
        let mut worker = planner(4.0);
        for k in 0..1500 {
            worker.sample(k, seg, d, ONE);
        }
        worker.solve_on_worker().unwrap();
        assert!(worker.resync_if_left(1500, &pushed(&worker)));
        let mut differ = false;
        let mut ended = None;
        for k in 1500..8000 {
            let a = light.sample(k, seg, d, ONE);
            differ |= a != heavy.sample(k, seg, d, ONE);
            assert_eq!(a, worker.sample(k, seg, d, ONE), "tick {k}");
            worker.after_output();
            if !light.recovering && ended.is_none() {
                ended = Some((k, light.x[0]));
            }
        }
        assert!(differ, "the recovery weight changed nothing");
        // The recovery ends at a block boundary once its plan is back at the reference (the
        // plan's yaw is sampled one tick on).
        let (k, yaw) = ended.expect("the recovery never ended");
        assert_eq!(k % 100, 0, "ended at tick {k}");
        assert!((yaw - 0.5).abs() <= 0.04 + 1e-3, "ended at yaw {yaw}");
    }

    /// The same plan however the ticks arrive: a gap is stepped through.
    #[test]
    fn a_gap_gives_the_same_plan() {
        let (seg, mut a, mut b, _) = twin_planners_on_a_square(0.1, Axes::new(0.3, 0.1), -0.2);
        let d = Axes::splat(0.0);
        for k in 0..6000 {
            a.sample(k, seg, d, ONE);
        }
        b.sample(0, seg, d, ONE);
        b.sample(4999, seg, d, ONE);
        assert_eq!(a.sample(6000, seg, d, ONE), b.sample(6000, seg, d, ONE));
    }
}
