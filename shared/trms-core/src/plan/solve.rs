//! One real-time iteration of the planner's optimal-control problem, cut into units of bounded
//! work so that a control tick runs exactly one.
//!
//! The problem, over the horizon of [`BLOCKS`] blocks that starts at the next block boundary:
//! choose the duty knots `z` (both axes, [`KNOTS`] per axis, linear between them) to minimise
//! `sum_b q |angle_b - r_b| + rho sum_i |z_i - z_{i-1}| / spacing_i` subject to the duty limits,
//! with `angle_b` the angles the model predicts at the block boundaries. It is the sampled error
//! index of the paper plus a total-variation price on the duty. Per block,
//! `plan.new_plan_steps` Gauss-Newton steps while a plan is new, `plan.gauss_newton_steps`
//! once it has settled, each: predict along the current knots, linearise (the
//! model's Jacobians, discretised by a third-order Taylor series), condense the sensitivities
//! of the angles to the knots, and solve the box-constrained QP in the knot increments; the
//! absolute values are weighted quadratics, reweighted each step (iteratively reweighted least
//! squares). The next step starts from the knots the last one found.
//!
//! The units of a step, in order (one per tick): predict the next boundary; each pair of
//! horizon blocks; each pair of rows of the Hessian; the gradient and bounds; each projected
//! Newton iteration.

// Small dense linear algebra reads best with explicit indices.
#![allow(clippy::needless_range_loop)]

use super::qp::BoxQp;
use crate::axes::Axes;
use crate::model::{Model, PlantInputs, Point};
use crate::reference::Segment;

/// Horizon length in blocks.
pub const BLOCKS: usize = 40;
/// Knot positions, in blocks after the first predicted boundary (move blocking: dense first,
/// sparse towards the end of the horizon, where only the trend matters).
pub const KNOTS: [usize; NK] = [1, 2, 3, 4, 5, 6, 8, 10, 12, 15, 20, 25, 30, 40];
/// Knots per axis.
pub const NK: usize = 14;
/// Decision variables: the knots of both axes, `2 i + axis` (0 = h, 1 = v).
pub const NV: usize = 2 * NK;
/// RK4 steps per block in the prediction.
const SUBSTEPS: usize = 2;
/// Rows of the Hessian formed per unit.
const HESSIAN_ROWS_PER_UNIT: usize = 2;
const HESSIAN_UNITS: usize = NV.div_ceil(HESSIAN_ROWS_PER_UNIT);
/// Horizon blocks simulated and linearised per unit: two, so that two Gauss-Newton steps fit
/// in a block of 100 ticks.
const HORIZON_BLOCKS_PER_UNIT: usize = 2;
const HORIZON_UNITS: usize = BLOCKS.div_ceil(HORIZON_BLOCKS_PER_UNIT);

/// Units of one Gauss-Newton step before the QP: predict, the horizon, the Hessian, the
/// gradient.
pub const SETUP_UNITS: usize = 1 + HORIZON_UNITS + HESSIAN_UNITS + 1;

/// The problem's weights (from the configuration).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Weights {
    /// `q`: weight of each axis' absolute angle error.
    pub angle: Axes<f64>,
    /// `rho`: price of duty variation per axis, in a plan the reference began.
    pub duty_rate: Axes<f64>,
    /// `rho` in a plan begun from the rig's state, after it had left the last one.
    pub recovery_duty_rate: Axes<f64>,
    /// Errors below this (rad) are weighted as if this large (the reweighting's floor).
    pub angle_floor_rad: f64,
    /// Duty steps below this are priced as if this large.
    pub duty_floor: f64,
    pub duty_min: Axes<f64>,
    pub duty_max: Axes<f64>,
    pub qp_iterations: usize,
    /// Gauss-Newton steps of each iteration (each from the last one's knots), once a plan
    /// has settled and in its first blocks (see `PlanConfig::new_plan_s`).
    pub gauss_newton_steps: usize,
    pub new_plan_steps: usize,
}

/// Duty at a horizon boundary as a weighted sum of the fixed first duty and the knots:
/// `(weight of u0, (knot, weight), (knot, weight))`.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Interp {
    w0: f64,
    a: (usize, f64),
    b: (usize, f64),
}

const fn interp_table() -> [Interp; BLOCKS + 1] {
    let mut t = [Interp {
        w0: 0.0,
        a: (0, 0.0),
        b: (0, 0.0),
    }; BLOCKS + 1];
    let mut b = 0;
    while b <= BLOCKS {
        let mut i = 0;
        while KNOTS[i] < b {
            i += 1;
        }
        let prev = if i == 0 { 0 } else { KNOTS[i - 1] };
        let w = (b - prev) as f64 / (KNOTS[i] - prev) as f64;
        t[b] = if i == 0 {
            Interp {
                w0: 1.0 - w,
                a: (0, w),
                b: (0, 0.0),
            }
        } else {
            Interp {
                w0: 0.0,
                a: (i, w),
                b: (i - 1, 1.0 - w),
            }
        };
        b += 1;
    }
    t
}

const INTERP: [Interp; BLOCKS + 1] = interp_table();

/// Decision variables that boundaries `0..=b` depend on, `ACTIVE[b]`: the knots their
/// interpolation reaches (both axes of each), a prefix of the variables since the knots come
/// in order. The sensitivities of the angles at those boundaries to every later variable are
/// exact zeros.
const fn active_table() -> [usize; BLOCKS + 1] {
    let mut t = [0; BLOCKS + 1];
    let mut b = 0;
    let mut reach = 0;
    while b <= BLOCKS {
        let w = INTERP[b];
        let last = if w.a.0 > w.b.0 { w.a.0 } else { w.b.0 };
        if b > 0 && last + 1 > reach {
            reach = last + 1;
        }
        t[b] = 2 * reach;
        b += 1;
    }
    t
}

const ACTIVE: [usize; BLOCKS + 1] = active_table();

/// The first row of the angle sensitivities `M` (`2 (b - 1) + axis` for boundary `b`) in
/// which variable `i` can be nonzero: the first boundary whose [`ACTIVE`] prefix includes it.
const fn first_row_table() -> [usize; NV] {
    let mut t = [0; NV];
    let mut i = 0;
    while i < NV {
        let mut b = 1;
        while ACTIVE[b] <= i {
            b += 1;
        }
        t[i] = 2 * (b - 1);
        i += 1;
    }
    t
}

const FIRST_ROW: [usize; NV] = first_row_table();

/// Duty at horizon boundary `b` for first duty `u0` and knots `z`.
#[inline]
pub fn duty_at(b: usize, u0: Axes<f64>, z: &[Axes<f64>; NK]) -> Axes<f64> {
    let w = INTERP[b.min(BLOCKS)];
    u0 * w.w0 + z[w.a.0] * w.a.1 + z[w.b.0] * w.b.1
}

/// Knots `z` re-sampled one block later (what remains of them after a block has passed),
/// with `u0` the duty at the old first boundary.
pub fn shift(u0: Axes<f64>, z: &[Axes<f64>; NK]) -> [Axes<f64>; NK] {
    std::array::from_fn(|i| duty_at(KNOTS[i] + 1, u0, z))
}

/// One tick of the model under a duty ramp `u0 -> u1`, by the explicit midpoint rule: the
/// plan's own state between its block boundaries, where a step is 1 ms and RK4's accuracy is
/// far below what the feedback corrects anyway, at half its cost.
pub fn step_tick(
    model: &Model,
    x: &[f64; 6],
    ramp: (Axes<f64>, Axes<f64>),
    load: Load,
    dt: f64,
) -> [f64; 6] {
    step_tick_at(model, x, &model.point_of(x), ramp, load, dt)
}

/// [`step_tick`] given the model's point at `x` (which the plan's output shares).
#[inline]
pub(crate) fn step_tick_at(
    model: &Model,
    x: &[f64; 6],
    pt: &Point,
    (u0, u1): (Axes<f64>, Axes<f64>),
    load: Load,
    dt: f64,
) -> [f64; 6] {
    let inp = |duty| plan_inputs(duty, load);
    let k1 = model.derivative_at(x, &inp(u0), pt);
    let k2 = model.derivative(&add(x, &k1, dt / 2.0), &inp(u0 + (u1 - u0) * 0.5));
    add(x, &k2, dt)
}

/// What the plan's model adds to the nominal rig: the estimated disturbance and, where it is
/// estimated, the rotors' thrust gain ([`crate::adapt`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Load {
    /// A constant yaw torque, N m, and a balance-shaped pitch torque, N m at level
    /// ([`PlantInputs::pitch_load_per_cos`]).
    pub torque: Axes<f64>,
    /// The rotors' thrust over the model's (1: the model's own).
    pub thrust_scale: Axes<f64>,
}

impl Load {
    /// Nothing beyond the model.
    pub const NONE: Load = Load::torque(Axes::new(0.0, 0.0));

    /// A disturbance torque alone, the thrust gain the model's.
    pub const fn torque(torque: Axes<f64>) -> Self {
        Self {
            torque,
            thrust_scale: Axes::new(1.0, 1.0),
        }
    }
}

/// The plant's inputs as the plan's model sees them: the rotors at `duty` with `load`'s
/// thrust gain, and its disturbance torques (see [`Solve::begin`]).
#[inline]
pub fn plan_inputs(duty: Axes<f64>, load: Load) -> PlantInputs {
    PlantInputs {
        duty,
        thrust_scale: load.thrust_scale,
        load_torque: Axes::new(load.torque.h, 0.0),
        pitch_load_per_cos: load.torque.v,
    }
}

/// One block of the model under a duty ramp `u0 -> u1`, by RK4, under `load` ([`plan_inputs`]).
pub fn simulate_block(
    model: &Model,
    x: &[f64; 6],
    (u0, u1): (Axes<f64>, Axes<f64>),
    load: Load,
    duration_s: f64,
    steps: usize,
) -> [f64; 6] {
    let first = model.derivative(x, &block_inputs(u0, u1, load, 0.0));
    simulate_block_from(model, x, first, (u0, u1), load, duration_s, steps)
}

/// The inputs at fraction `a` of a block's ramp `u0 -> u1`.
#[inline]
fn block_inputs(u0: Axes<f64>, u1: Axes<f64>, load: Load, a: f64) -> PlantInputs {
    plan_inputs(u0 + (u1 - u0) * a, load)
}

/// [`simulate_block`] given the derivative at its start, `first` (the model at
/// `block_inputs(u0, u1, load, 0.0)`), which a caller that linearises there has already.
fn simulate_block_from(
    model: &Model,
    x: &[f64; 6],
    first: [f64; 6],
    (u0, u1): (Axes<f64>, Axes<f64>),
    load: Load,
    duration_s: f64,
    steps: usize,
) -> [f64; 6] {
    let h = duration_s / steps as f64;
    let inp = |a: f64| block_inputs(u0, u1, load, a);
    let mut x = *x;
    for s in 0..steps {
        let a0 = s as f64 / steps as f64;
        let (ib, ic) = (inp(a0 + 0.5 / steps as f64), inp(a0 + 1.0 / steps as f64));
        let k1 = if s == 0 {
            first
        } else {
            model.derivative(&x, &inp(a0))
        };
        let k2 = model.derivative(&add(&x, &k1, h / 2.0), &ib);
        let k3 = model.derivative(&add(&x, &k2, h / 2.0), &ib);
        let k4 = model.derivative(&add(&x, &k3, h), &ic);
        for i in 0..6 {
            x[i] += h / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i]);
        }
    }
    x
}

#[inline]
fn add(x: &[f64; 6], k: &[f64; 6], s: f64) -> [f64; 6] {
    std::array::from_fn(|i| x[i] + s * k[i])
}

type M6 = [[f64; 6]; 6];

fn mul6(a: &M6, b: &M6) -> M6 {
    let mut c = [[0.0; 6]; 6];
    for i in 0..6 {
        for k in 0..6 {
            let aik = a[i][k];
            if aik != 0.0 {
                for j in 0..6 {
                    c[i][j] += aik * b[k][j];
                }
            }
        }
    }
    c
}

/// Where the iteration is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Stage {
    Predict,
    Horizon(usize),
    Hessian(usize),
    Gradient,
    Qp(usize),
    Ready,
}

/// One real-time iteration in progress.
#[derive(Debug, Clone)]
pub struct Solve {
    stage: Stage,
    block_s: f64,
    /// Plan state and ramp of the block now running, the horizon's start time and segment.
    x_now: [f64; 6],
    u_cur: Axes<f64>,
    u0: Axes<f64>,
    t0: f64,
    segment: Segment,
    /// The estimated disturbance held over the horizon ([`plan_inputs`]).
    load: Load,
    /// The knots being improved (the linearisation point).
    z: [Axes<f64>; NK],
    /// Horizon state at the current boundary and its sensitivity to the knots.
    x: [f64; 6],
    s: [[f64; NV]; 6],
    /// Angle rows of the sensitivities at boundaries 1..=BLOCKS, their residuals and weights.
    m: [[f64; NV]; 2 * BLOCKS],
    res: [f64; 2 * BLOCKS],
    w: [f64; 2 * BLOCKS],
    qp: BoxQp<NV>,
    /// Gauss-Newton steps finished in this iteration.
    steps_done: usize,
    /// The iteration is one of a new plan's first: it takes `new_plan_steps` steps.
    new_plan: bool,
    /// The plan began from the rig's state (a recovery): its duty variation is priced at
    /// `recovery_duty_rate`.
    recovery: bool,
}

impl Solve {
    pub fn new(block_s: f64) -> Self {
        Self {
            stage: Stage::Ready,
            block_s,
            x_now: [0.0; 6],
            u_cur: Axes::splat(0.0),
            u0: Axes::splat(0.0),
            t0: 0.0,
            segment: Segment::Hold {
                level_rad: Axes::splat(0.0),
            },
            load: Load::NONE,
            z: [Axes::splat(0.0); NK],
            x: [0.0; 6],
            s: [[0.0; NV]; 6],
            m: [[0.0; NV]; 2 * BLOCKS],
            res: [0.0; 2 * BLOCKS],
            w: [0.0; 2 * BLOCKS],
            qp: BoxQp::default(),
            steps_done: 0,
            new_plan: false,
            recovery: false,
        }
    }

    /// Starts an iteration for the horizon that begins after the block now running: plan
    /// state `x_now` with the ramp `u_cur -> u0` over this block, knots `z` after it, the
    /// horizon starting at time `t0` within `segment`, under `load` ([`plan_inputs`]);
    /// `new_plan`: one of a new plan's first iterations; `recovery`: of a plan begun from the
    /// rig's state.
    pub fn begin(
        &mut self,
        x_now: [f64; 6],
        (u_cur, u0): (Axes<f64>, Axes<f64>),
        z: [Axes<f64>; NK],
        (t0, segment): (f64, Segment),
        (load, new_plan, recovery): (Load, bool, bool),
    ) {
        self.x_now = x_now;
        self.u_cur = u_cur;
        self.u0 = u0;
        self.z = z;
        self.t0 = t0;
        self.segment = segment;
        self.load = load;
        self.stage = Stage::Predict;
        self.steps_done = 0;
        self.new_plan = new_plan;
        self.recovery = recovery;
    }

    pub fn is_ready(&self) -> bool {
        self.stage == Stage::Ready
    }

    /// The improved knots (the linearisation point plus the QP's increment).
    pub fn result(&self) -> [Axes<f64>; NK] {
        std::array::from_fn(|i| self.z[i] + Axes::new(self.qp.z[2 * i], self.qp.z[2 * i + 1]))
    }

    /// Runs the next unit of work; returns true while there is more.
    pub fn unit(&mut self, model: &Model, wts: &Weights) -> bool {
        self.stage = match self.stage {
            Stage::Predict => {
                self.x = simulate_block(
                    model,
                    &self.x_now,
                    (self.u_cur, self.u0),
                    self.load,
                    self.block_s,
                    SUBSTEPS,
                );
                self.s = [[0.0; NV]; 6];
                Stage::Horizon(0)
            }
            Stage::Horizon(u) => {
                let first = u * HORIZON_BLOCKS_PER_UNIT;
                for b in first..(first + HORIZON_BLOCKS_PER_UNIT).min(BLOCKS) {
                    self.horizon_block(model, wts, b);
                }
                if u + 1 < HORIZON_UNITS {
                    Stage::Horizon(u + 1)
                } else {
                    Stage::Hessian(0)
                }
            }
            Stage::Hessian(u) => {
                self.hessian_rows(u * HESSIAN_ROWS_PER_UNIT);
                if u + 1 < HESSIAN_UNITS {
                    Stage::Hessian(u + 1)
                } else {
                    Stage::Gradient
                }
            }
            Stage::Gradient => {
                self.gradient_and_bounds(wts);
                self.qp.start();
                Stage::Qp(0)
            }
            Stage::Qp(i) => {
                self.qp.iterate();
                if i + 1 < wts.qp_iterations && !self.qp.done {
                    Stage::Qp(i + 1)
                } else if self.steps_done + 1
                    < if self.new_plan {
                        wts.new_plan_steps
                    } else {
                        wts.gauss_newton_steps
                    }
                {
                    // The next step linearises along this one's knots.
                    self.steps_done += 1;
                    self.z = self.result();
                    Stage::Predict
                } else {
                    Stage::Ready
                }
            }
            Stage::Ready => Stage::Ready,
        };
        self.stage != Stage::Ready
    }

    /// Simulates horizon block `b`, linearises it and extends the sensitivities.
    ///
    /// The sensitivities' columns of knots that no boundary up to `b + 1` has reached yet
    /// are exact zeros and are left out of the products ([`ACTIVE`]), as are the zero
    /// entries of the duty's input matrix (the duties enter the rotor lags alone): each
    /// remaining sum still adds its terms in the same order, and what is left out would add
    /// only zeros, so the result is bit for bit the full products'.
    fn horizon_block(&mut self, model: &Model, wts: &Weights, b: usize) {
        let (ua, ub) = (
            duty_at(b, self.u0, &self.z),
            duty_at(b + 1, self.u0, &self.z),
        );
        // Linearised where the block's simulation starts; the matrices do not depend on the
        // duty, the simulation's first stage is this derivative.
        let lin = model.linearize(&self.x, &block_inputs(ua, ub, self.load, 0.0));
        self.x = simulate_block_from(
            model,
            &self.x,
            lin.derivative,
            (ua, ub),
            self.load,
            self.block_s,
            SUBSTEPS,
        );
        // Discretisation: Ad = I + AT + (AT)^2/2 + (AT)^3/6; first-order-hold input matrices
        // B0 = T (I/2 + AT/6 + (AT)^2/24) B, B1 = T (I/2 + AT/3 + (AT)^2/8) B, where B's
        // only entries are the duty gains at rows 4 (h) and 5 (v).
        let t = self.block_s;
        let at: M6 = std::array::from_fn(|i| std::array::from_fn(|j| lin.state[i][j] * t));
        let at2 = mul6(&at, &at);
        let at3 = mul6(&at2, &at);
        let mut ad = [[0.0; 6]; 6];
        for i in 0..6 {
            for j in 0..6 {
                let id = if i == j { 1.0 } else { 0.0 };
                ad[i][j] = id + at[i][j] + at2[i][j] / 2.0 + at3[i][j] / 6.0;
            }
        }
        let mut b0 = [[0.0; 2]; 6];
        let mut b1 = [[0.0; 2]; 6];
        for i in 0..6 {
            for (a, (j, gain)) in [(4, lin.duty.h), (5, lin.duty.v)].into_iter().enumerate() {
                let id = if i == j { 1.0 } else { 0.0 };
                let p0 = t * (id / 2.0 + at[i][j] / 6.0 + at2[i][j] / 24.0);
                let p1 = t * (id / 2.0 + at[i][j] / 3.0 + at2[i][j] / 8.0);
                // 0.0 + x: the full product's sum starts at +0.
                b0[i][a] = 0.0 + p0 * gain;
                b1[i][a] = 0.0 + p1 * gain;
            }
        }
        // S <- Ad S + B0 E_b + B1 E_{b+1}.
        let cols = ACTIVE[b + 1];
        let mut s = [[0.0; NV]; 6];
        for (i, row) in s.iter_mut().enumerate() {
            for k in 0..6 {
                let a = ad[i][k];
                if a != 0.0 {
                    for (r, sk) in row[..cols].iter_mut().zip(&self.s[k][..cols]) {
                        *r += a * sk;
                    }
                }
            }
        }
        for (bb, mat) in [(b, &b0), (b + 1, &b1)] {
            let w = INTERP[bb];
            for (knot, wk) in [w.a, w.b] {
                if wk != 0.0 {
                    for (i, row) in s.iter_mut().enumerate() {
                        row[2 * knot] += mat[i][0] * wk;
                        row[2 * knot + 1] += mat[i][1] * wk;
                    }
                }
            }
        }
        self.s = s;
        // The cost rows at boundary b + 1: angle residuals, reweighted towards |e|.
        let r = self.segment.at(self.t0 + (b + 1) as f64 * self.block_s);
        for (a, (x, rr, q)) in [(self.x[0], r.h, wts.angle.h), (self.x[1], r.v, wts.angle.v)]
            .into_iter()
            .enumerate()
        {
            let e = x - rr;
            self.res[2 * b + a] = e;
            self.w[2 * b + a] = q / e.abs().max(wts.angle_floor_rad);
            self.m[2 * b + a] = self.s[a];
        }
    }

    /// Rows `from..from + HESSIAN_ROWS_PER_UNIT` of `M' W M` (and their mirror).
    ///
    /// Row by row of `M` (an update of the whole Hessian row at once, which vectorises),
    /// skipping the rows of `M` where variable `i` has no effect yet and, in each, the
    /// columns of variables that have none ([`FIRST_ROW`], [`ACTIVE`]): each sum still adds
    /// its terms in the order of `r`, and a skipped term is an exact zero, so the result is
    /// bit for bit the plain triple loop's.
    fn hessian_rows(&mut self, from: usize) {
        for i in from..(from + HESSIAN_ROWS_PER_UNIT).min(NV) {
            let mut row = [0.0; NV];
            for r in FIRST_ROW[i]..2 * BLOCKS {
                let wm = self.w[r] * self.m[r][i];
                if wm != 0.0 {
                    let cols = ACTIVE[r / 2 + 1];
                    for (h, m) in row[i..cols].iter_mut().zip(&self.m[r][i..cols]) {
                        *h += wm * m;
                    }
                }
            }
            for j in i..NV {
                self.qp.h[i][j] = row[j];
                self.qp.h[j][i] = row[j];
            }
        }
    }

    /// The gradient, the duty-variation price (a path of springs from `u0` through the knots,
    /// reweighted towards |step|) and the bounds on the increments.
    fn gradient_and_bounds(&mut self, wts: &Weights) {
        for i in 0..NV {
            let mut g = 0.0;
            // Earlier rows of `M` are zero in column `i` (see `hessian_rows`).
            for r in FIRST_ROW[i]..2 * BLOCKS {
                g += self.w[r] * self.m[r][i] * self.res[r];
            }
            self.qp.g[i] = g;
        }
        let rate = if self.recovery {
            wts.recovery_duty_rate
        } else {
            wts.duty_rate
        };
        let mut prev_knot = 0;
        for i in 0..NK {
            let spacing = (KNOTS[i] - prev_knot) as f64;
            prev_knot = KNOTS[i];
            let prev = if i == 0 { self.u0 } else { self.z[i - 1] };
            let step = self.z[i] - prev;
            for (a, (st, rho)) in [(step.h, rate.h), (step.v, rate.v)].into_iter().enumerate() {
                let k = rho / spacing * wts.duty_floor / st.abs().max(wts.duty_floor);
                let vi = 2 * i + a;
                self.qp.h[vi][vi] += k;
                self.qp.g[vi] += k * st;
                if i > 0 {
                    let vj = 2 * (i - 1) + a;
                    self.qp.h[vj][vj] += k;
                    self.qp.h[vi][vj] -= k;
                    self.qp.h[vj][vi] -= k;
                    self.qp.g[vj] -= k * st;
                }
            }
        }
        for i in 0..NK {
            self.qp.lo[2 * i] = wts.duty_min.h - self.z[i].h;
            self.qp.hi[2 * i] = wts.duty_max.h - self.z[i].h;
            self.qp.lo[2 * i + 1] = wts.duty_min.v - self.z[i].v;
            self.qp.hi[2 * i + 1] = wts.duty_max.v - self.z[i].v;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn interpolation_passes_through_the_knots_and_holds_after_the_last() {
        let u0 = Axes::new(0.1, 0.2);
        let z: [Axes<f64>; NK] = std::array::from_fn(|i| Axes::splat(i as f64));
        assert_eq!(duty_at(0, u0, &z), u0);
        for (i, &k) in KNOTS.iter().enumerate() {
            let d = duty_at(k, u0, &z);
            assert!((d.h - i as f64).abs() < 1e-12, "knot {i}: {d:?}");
        }
        // Between knots 6 (block 8) and 7 (block 10): halfway at block 9.
        assert!((duty_at(9, u0, &z).h - 6.5).abs() < 1e-12);
        // Shifting by one block keeps a ramp's values.
        let s = shift(u0, &z);
        assert!((s[6].h - duty_at(9, u0, &z).h).abs() < 1e-12);
    }

    /// The prefixes of variables that the boundaries reach, and the first row of each
    /// variable, agree with the interpolation weights: a boundary's duty has no weight on a
    /// variable outside its prefix, and the boundary that first reaches a variable gives it
    /// weight.
    #[test]
    fn the_active_prefixes_follow_the_interpolation() {
        let weight = |b: usize, knot: usize| {
            let w = INTERP[b];
            [w.a, w.b]
                .into_iter()
                .filter(|&(k, wk)| k == knot && wk != 0.0)
                .count()
        };
        for b in 0..=BLOCKS {
            let reached = (0..=b).flat_map(|bb| (0..NK).filter(move |&k| weight(bb, k) > 0));
            let prefix = reached.map(|k| 2 * (k + 1)).max().unwrap_or(0);
            assert_eq!(ACTIVE[b], prefix, "boundary {b}");
        }
        assert_eq!(ACTIVE[BLOCKS], NV);
        for i in 0..NV {
            let b = FIRST_ROW[i] / 2 + 1;
            assert!(weight(b, i / 2) > 0, "variable {i}: first boundary {b}");
            assert!(b == 1 || ACTIVE[b - 1] <= i, "variable {i}");
        }
    }

    /// The plan's tick by the midpoint rule stays on the RK4 trajectory: a second of a hard
    /// manoeuvre (full tail duty one way, the main rotor spinning down, a load) ends within
    /// 1e-6 of the angles' motion and 1e-4 of the other states' of what RK4 predicts: far
    /// below an encoder count (1.5e-3 rad), and the plan restarts from it every block anyway.
    #[test]
    fn the_midpoint_tick_follows_rk4() {
        let model = Model::default();
        let (dt, load) = (1e-3, Load::torque(Axes::new(0.002, -0.01)));
        let x0 = [0.3, -0.4, 0.01, 0.0, 0.2, 0.9];
        let (mut a, mut b) = (x0, x0);
        for k in 0..1000 {
            let ramp = (
                Axes::new(0.7, 0.9 - 0.0005 * k as f64),
                Axes::new(0.7, 0.9 - 0.0005 * (k + 1) as f64),
            );
            a = step_tick(&model, &a, ramp, load, dt);
            b = simulate_block(&model, &b, ramp, load, dt, 1);
        }
        for i in 0..6 {
            let moved = (b[i] - x0[i]).abs();
            assert!(moved > 1e-3, "state {i} hardly moved: {moved}");
            let tol = if i < 2 { 1e-6 } else { 1e-4 };
            assert!(
                (a[i] - b[i]).abs() < tol * moved,
                "state {i}: {} vs {}",
                a[i],
                b[i]
            );
        }
    }

    /// The Hessian, formed row by row of `M` with the zero rows skipped, is bit for bit the
    /// plain `sum_r w_r m_ri m_rj` in the order of `r`.
    #[test]
    fn the_hessian_is_the_plain_sum_bit_for_bit() {
        let model = Model::default();
        let wts = Weights {
            angle: Axes::new(4.0, 1.0),
            duty_rate: Axes::new(4.0, 10.0),
            recovery_duty_rate: Axes::new(4.0, 10.0),
            angle_floor_rad: 0.02,
            duty_floor: 0.05,
            duty_min: Axes::new(-0.65, -1.0),
            duty_max: Axes::new(0.7, 1.0),
            qp_iterations: 0,
            gauss_newton_steps: 1,
            new_plan_steps: 1,
        };
        let z: [Axes<f64>; NK] = std::array::from_fn(|i| Axes::new(0.1 - 0.02 * i as f64, 0.7));
        let seg = Segment::Hold {
            level_rad: Axes::new(0.3, 0.1),
        };
        let mut sv = Solve::new(0.1);
        let x0 = [0.0, -0.3, 0.0, 0.0, 0.1, 0.6];
        sv.begin(
            x0,
            (Axes::new(0.1, 0.6), Axes::new(0.1, 0.65)),
            z,
            (0.0, seg),
            (Load::NONE, false, false),
        );
        while sv.stage != Stage::Gradient {
            sv.unit(&model, &wts);
        }
        // Knots after the first have no effect on the first boundaries: rows are skipped.
        assert_eq!(sv.m[0][NV - 1], 0.0);
        for i in 0..NV {
            for j in 0..NV {
                let mut h = 0.0;
                for r in 0..2 * BLOCKS {
                    h += sv.w[r] * sv.m[r][i.min(j)] * sv.m[r][i.max(j)];
                }
                assert_eq!(sv.qp.h[i][j].to_bits(), h.to_bits(), "({i}, {j})");
            }
        }
    }

    /// The discretised sensitivities agree with finite differences of the simulation.
    #[test]
    fn sensitivities_match_finite_differences() {
        let model = Model::default();
        let wts = Weights {
            angle: Axes::splat(1.0),
            duty_rate: Axes::splat(0.1),
            recovery_duty_rate: Axes::splat(0.1),
            angle_floor_rad: 0.02,
            duty_floor: 0.05,
            duty_min: Axes::new(-0.65, -1.0),
            duty_max: Axes::new(0.7, 1.0),
            qp_iterations: 0,
            gauss_newton_steps: 1,
            new_plan_steps: 1,
        };
        let x0 = [0.0, -0.3, 0.0, 0.0, 0.1, 0.6];
        let u = Axes::new(0.1, 0.6);
        let z: [Axes<f64>; NK] = std::array::from_fn(|i| Axes::new(0.1 + 0.01 * i as f64, 0.7));
        let seg = Segment::Hold {
            level_rad: Axes::splat(0.0),
        };
        let mut sv = Solve::new(0.1);
        sv.begin(x0, (u, u), z, (0.0, seg), (Load::NONE, false, false));
        sv.unit(&model, &wts); // predict
        let x_start = sv.x;
        for b in 0..BLOCKS {
            sv.unit(&model, &wts);
            let _ = b;
        }
        // Angle at the end of the horizon as a function of knot 3 (pitch), by simulation.
        let end_pitch = |dz: f64| {
            let mut zz = z;
            zz[3].v += dz;
            let mut x = x_start;
            for b in 0..BLOCKS {
                x = simulate_block(
                    &model,
                    &x,
                    (duty_at(b, u, &zz), duty_at(b + 1, u, &zz)),
                    Load::NONE,
                    0.1,
                    SUBSTEPS,
                );
            }
            x[1]
        };
        let fd = (end_pitch(1e-5) - end_pitch(-1e-5)) / 2e-5;
        let lin = sv.m[2 * (BLOCKS - 1) + 1][2 * 3 + 1];
        assert!(
            (fd - lin).abs() < 0.03 * fd.abs().max(1e-3),
            "sensitivity {lin} vs finite difference {fd}"
        );
    }
}
