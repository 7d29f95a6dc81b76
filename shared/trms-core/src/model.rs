//! The TRMS equations: the momentum-form plant of spec section 1 (paper eq. 1-4) and the
//! control-model terms `f1`, `g1`, `rho1`, `J1` of spec section 2 (paper eq. 8-12, 37).
//!
//! One type owns the parameters and the derived inertia constants, so the plant and the
//! controller can never disagree about what `A`..`F` or `J_v` are.

use crate::axes::Axes;
use crate::params::{CentrifugalCoefficient, Params, ParamsError};

/// The terms of the angular accelerations at one state (see [`Model::acceleration_terms`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AccelerationTerms {
    /// `f1(x1, x2)`, rad/s^2.
    pub f1: Axes<f64>,
    /// `g1(x1)`, 1/(kg m).
    pub g1: Axes<f64>,
    /// `rho1(x3)`, N.
    pub thrust: Axes<f64>,
    /// `(J_h(a_v), J_v)`, kg m^2.
    pub inertia: Axes<f64>,
    /// The rotor reactions of the duty, rad/s^2.
    pub reaction: Axes<f64>,
}

impl AccelerationTerms {
    /// The angular accelerations with the thrusts scaled by `thrust_scale` and a load torque
    /// (N m) on top.
    #[inline]
    pub fn total(&self, thrust_scale: Axes<f64>, load_torque: Axes<f64>) -> Axes<f64> {
        self.f1 + self.g1 * self.thrust * thrust_scale + load_torque / self.inertia + self.reaction
    }
}

/// The model linearised at one state and input (see [`Model::linearize`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Linearization {
    /// [`Model::derivative`] there.
    pub derivative: [f64; 6],
    /// `d f / d x` (rows: the derivative of each state; columns: the states).
    pub state: [[f64; 6]; 6],
    /// `d f / d duty` ([`Model::duty_gain`]).
    pub duty: Axes<f64>,
}

/// The terms of the model at one pitch and rotor state that every equation needs, evaluated
/// once (see [`Model::point`]): the sine and cosine of the pitch and the rotor polynomials are
/// most of what the model costs, and one tick asks for them many times over (the plan's
/// output and its next step, the observer's acceleration terms). Each equation computes from
/// these exactly what it computed from the angle and rotor itself, so sharing a point changes
/// no result, bit for bit.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Point {
    /// The rotor states clamped to the polynomials' fitted range.
    u: Axes<f64>,
    /// Rotor speeds `P1(u)`, rad/s.
    w: Axes<f64>,
    sv: f64,
    cv: f64,
    j_h: f64,
}

impl Point {
    /// `cos(pitch)`.
    #[inline]
    pub(crate) fn cos_pitch(&self) -> f64 {
        self.cv
    }

    /// `J_h(pitch)`, kg m^2.
    #[inline]
    pub(crate) fn j_h(&self) -> f64 {
        self.j_h
    }
}

/// Momentum-form plant state `[a_h, a_v, H_h, H_v, u_hh, u_vv]`.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct MomentumState {
    /// Yaw and pitch angle, rad.
    pub angle: Axes<f64>,
    /// Horizontal and vertical angular momentum, N m s.
    pub momentum: Axes<f64>,
    /// Filtered tail (`h`) and main (`v`) rotor inputs, normalised duty.
    pub rotor: Axes<f64>,
}

impl MomentumState {
    pub fn to_array(&self) -> [f64; 6] {
        [
            self.angle.h,
            self.angle.v,
            self.momentum.h,
            self.momentum.v,
            self.rotor.h,
            self.rotor.v,
        ]
    }
    pub fn from_array(x: &[f64; 6]) -> Self {
        Self {
            angle: Axes::new(x[0], x[1]),
            momentum: Axes::new(x[2], x[3]),
            rotor: Axes::new(x[4], x[5]),
        }
    }
}

/// Rate-form state `x_p = [a_h, a_v, Omega_h, Omega_v, u_hh, u_vv]` (paper eq. 5), the form
/// the controller reasons in and the form a lab records.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct RateState {
    /// x1: yaw and pitch angle, rad.
    pub angle: Axes<f64>,
    /// x2: yaw and pitch rate, rad/s.
    pub rate: Axes<f64>,
    /// x3: filtered rotor inputs, normalised duty.
    pub rotor: Axes<f64>,
}

/// Disturbances acting on the plant at one instant (faults of the scenario).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PlantInputs {
    /// Applied (already clamped) duty.
    pub duty: Axes<f64>,
    /// Thrust multiplier per rotor: 1 = healthy, 0.8 = 20 % loss of effectiveness.
    pub thrust_scale: Axes<f64>,
    /// External torque added to `dH/dt` per axis, N m (pitch: positive nose-up).
    pub load_torque: Axes<f64>,
    /// A pitch torque that scales with cos(pitch), N m at level: the shape of a balance the
    /// model gets wrong (a mass or an arm off: gravity's torque on it goes as the cosine),
    /// which the plan gives the disturbance it estimated at one pitch when it predicts others.
    pub pitch_load_per_cos: f64,
}

impl PlantInputs {
    /// The external torques at `pitch`: the constant ones and the balance-shaped one. No
    /// cosine where there is no balance-shaped torque (the observer's model, every tick).
    #[inline]
    pub fn load_at(&self, pitch: f64) -> Axes<f64> {
        if self.pitch_load_per_cos == 0.0 {
            return self.load_torque;
        }
        Axes::new(
            self.load_torque.h,
            self.load_torque.v + self.pitch_load_per_cos * pitch.cos(),
        )
    }
}

/// Parameters plus derived constants.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Model {
    pub p: Params,
    pub a: f64,
    pub b: f64,
    pub c: f64,
    pub d: f64,
    pub e: f64,
    pub f: f64,
    pub j_v: f64,
    /// The coefficient multiplying `Omega_h^2 cos sin` in the pitch equation.
    pub centrifugal: f64,
}

impl Default for Model {
    fn default() -> Self {
        Self::new(Params::default()).expect("built-in parameters are valid")
    }
}

impl Model {
    pub fn new(p: Params) -> Result<Self, ParamsError> {
        p.validate()?;
        let a = (p.m_t / 2.0 + p.m_tr + p.m_ts) * p.l_t;
        let b = (p.m_m / 2.0 + p.m_mr + p.m_ms) * p.l_m;
        let c = (p.m_b / 2.0) * p.l_b + p.m_cb * p.l_cb;
        let d = p.m_b * p.l_b.powi(2) / 3.0 + p.m_cb * p.l_cb.powi(2);
        let e = (p.m_m / 3.0 + p.m_mr + p.m_ms) * p.l_m.powi(2)
            + (p.m_t / 3.0 + p.m_tr + p.m_ts) * p.l_t.powi(2);
        let f = p.m_ms * p.r_ms.powi(2) + (p.m_ts / 2.0) * p.r_ts.powi(2);
        let j_v = p.m_mr * p.l_m.powi(2)
            + p.m_m * p.l_m.powi(2) / 3.0
            + p.m_cb * p.l_cb.powi(2)
            + p.m_b * p.l_b.powi(2) / 3.0
            + p.m_tr * p.l_t.powi(2)
            + p.m_t * p.l_t.powi(2) / 3.0
            + p.m_ms * (p.r_ms.powi(2) / 2.0 + p.l_m.powi(2))
            + p.m_ts * (p.r_ts.powi(2) + p.l_t.powi(2));
        let centrifugal = match p.centrifugal {
            CentrifugalCoefficient::Paper => a + b + c,
            CentrifugalCoefficient::Lagrangian => e - d,
        };
        Ok(Self {
            p,
            a,
            b,
            c,
            d,
            e,
            f,
            j_v,
            centrifugal,
        })
    }

    /// Yaw moment of inertia `J_h(a_v) = D sin^2 + E cos^2 + F`.
    #[inline]
    pub fn j_h(&self, pitch: f64) -> f64 {
        let (s, c) = pitch.sin_cos();
        self.j_h_of(s, c)
    }

    /// [`Model::j_h`] from the pitch's sine and cosine, for callers that need them anyway.
    #[inline]
    fn j_h_of(&self, sin: f64, cos: f64) -> f64 {
        self.d * sin * sin + self.e * cos * cos + self.f
    }

    /// Rotor speeds `w = P1(u)` in rad/s; the input is clamped to the polynomials' fitted range.
    #[inline]
    pub fn rotor_speed(&self, rotor: Axes<f64>) -> Axes<f64> {
        Axes::new(
            self.p.p_h1.eval(rotor.h.clamp(-1.0, 1.0)),
            self.p.p_v1.eval(rotor.v.clamp(-1.0, 1.0)),
        )
    }

    /// Thrusts `rho1(x3) = kbal P2(P1(u))` in N (paper eq. 11).
    #[inline]
    pub fn thrust(&self, rotor: Axes<f64>) -> Axes<f64> {
        self.thrust_of(self.rotor_speed(rotor))
    }

    /// [`Model::thrust`] at a point.
    #[inline]
    pub(crate) fn thrust_at(&self, pt: &Point) -> Axes<f64> {
        self.thrust_of(pt.w)
    }

    /// [`Model::thrust`] from the rotor speeds.
    #[inline]
    fn thrust_of(&self, w: Axes<f64>) -> Axes<f64> {
        Axes::new(
            self.p.kbal * self.p.p_h2.eval(w.h),
            self.p.kbal * self.p.p_v2.eval(w.v),
        )
    }

    /// Tail thrust alone, N (for per-axis inversions).
    #[inline]
    pub fn thrust_h(&self, u: f64) -> f64 {
        self.p.kbal * self.p.p_h2.eval(self.p.p_h1.eval(u.clamp(-1.0, 1.0)))
    }

    /// Main thrust alone, N.
    #[inline]
    pub fn thrust_v(&self, u: f64) -> f64 {
        self.p.kbal * self.p.p_v2.eval(self.p.p_v1.eval(u.clamp(-1.0, 1.0)))
    }

    /// `J1 = d rho1 / d x3` in N per unit duty (paper eq. 37), by the chain rule.
    #[inline]
    pub fn thrust_slope(&self, rotor: Axes<f64>) -> Axes<f64> {
        let u = rotor.map(|x| x.clamp(-1.0, 1.0));
        self.thrust_slope_of(u, self.rotor_speed(u))
    }

    /// [`Model::thrust_slope`] at a point.
    #[inline]
    pub(crate) fn thrust_slope_at(&self, pt: &Point) -> Axes<f64> {
        self.thrust_slope_of(pt.u, pt.w)
    }

    /// [`Model::thrust_slope`] from the clamped rotor states `u` and their speeds `w`.
    #[inline]
    fn thrust_slope_of(&self, u: Axes<f64>, w: Axes<f64>) -> Axes<f64> {
        Axes::new(
            self.p.kbal * self.p.p_h2.eval_derivative(w.h) * self.p.p_h1.eval_derivative(u.h),
            self.p.kbal * self.p.p_v2.eval_derivative(w.v) * self.p.p_v1.eval_derivative(u.v),
        )
    }

    /// The share of the angle rates that the rotors' spin gives (the rotor terms of
    /// [`Model::rates`]): the main rotor's in yaw, the tail rotor's in pitch, rad/s.
    #[inline]
    pub fn reaction_rate(&self, pitch: f64, rotor: Axes<f64>) -> Axes<f64> {
        self.reaction_rate_at(&self.point(pitch, rotor))
    }

    #[inline]
    pub(crate) fn reaction_rate_at(&self, pt: &Point) -> Axes<f64> {
        Axes::new(
            self.p.j_mr * pt.w.v * pt.cv / pt.j_h,
            self.p.j_tr * pt.w.h / self.j_v,
        )
    }

    /// Angular rates from momenta (paper eq. 4).
    #[inline]
    pub fn rates(&self, x: &MomentumState) -> Axes<f64> {
        self.rates_at(x, &self.point(x.angle.v, x.rotor))
    }

    /// [`Model::rates`] at `x`'s point.
    #[inline]
    fn rates_at(&self, x: &MomentumState, pt: &Point) -> Axes<f64> {
        Axes::new(
            (x.momentum.h + self.p.j_mr * pt.w.v * pt.cv) / pt.j_h,
            (x.momentum.v + self.p.j_tr * pt.w.h) / self.j_v,
        )
    }

    /// Momenta from rates: the inverse of [`Model::rates`].
    pub fn momentum_state(&self, x: &RateState) -> MomentumState {
        let w = self.rotor_speed(x.rotor);
        MomentumState {
            angle: x.angle,
            momentum: Axes::new(
                self.j_h(x.angle.v) * x.rate.h - self.p.j_mr * w.v * x.angle.v.cos(),
                self.j_v * x.rate.v - self.p.j_tr * w.h,
            ),
            rotor: x.rotor,
        }
    }

    #[inline]
    pub fn rate_state(&self, x: &MomentumState) -> RateState {
        self.rate_state_at(x, &self.point(x.angle.v, x.rotor))
    }

    /// [`Model::rate_state`] at `x`'s point.
    #[inline]
    pub(crate) fn rate_state_at(&self, x: &MomentumState, pt: &Point) -> RateState {
        RateState {
            angle: x.angle,
            rate: self.rates_at(x, pt),
            rotor: x.rotor,
        }
    }

    /// Time derivative of the momentum-form state (paper eq. 1-4).
    #[inline]
    pub fn derivative(&self, x: &[f64; 6], inp: &PlantInputs) -> [f64; 6] {
        self.derivative_at(x, inp, &self.point_of(x))
    }

    /// The shared terms at `pitch` and `rotor` ([`Point`]).
    #[inline]
    pub(crate) fn point(&self, pitch: f64, rotor: Axes<f64>) -> Point {
        let (sv, cv) = pitch.sin_cos();
        let u = rotor.map(|x| x.clamp(-1.0, 1.0));
        Point {
            u,
            w: self.rotor_speed(u),
            sv,
            cv,
            j_h: self.j_h_of(sv, cv),
        }
    }

    /// [`Model::point`] of a momentum-form state.
    #[inline]
    pub(crate) fn point_of(&self, x: &[f64; 6]) -> Point {
        self.point(x[1], Axes::new(x[4], x[5]))
    }

    #[inline]
    pub(crate) fn derivative_at(&self, x: &[f64; 6], inp: &PlantInputs, pt: &Point) -> [f64; 6] {
        let s = MomentumState::from_array(x);
        let p = &self.p;
        let (w, sv, cv, j_h) = (pt.w, pt.sv, pt.cv, pt.j_h);
        let thrust =
            Axes::new(p.kbal * p.p_h2.eval(w.h), p.kbal * p.p_v2.eval(w.v)) * inp.thrust_scale;
        let rate = Axes::new(
            (s.momentum.h + p.j_mr * w.v * cv) / j_h,
            (s.momentum.v + p.j_tr * w.h) / self.j_v,
        );
        let dh_h = thrust.h * p.l_t * cv - p.f_h * rate.h + inp.load_torque.h;
        let dh_v = thrust.v * p.l_m - p.f_v * rate.v + p.g * ((self.a - self.b) * cv - self.c * sv)
            - rate.h * rate.h * self.centrifugal * cv * sv
            + inp.load_torque.v
            + inp.pitch_load_per_cos * cv;
        [
            rate.h,
            rate.v,
            dh_h,
            dh_v,
            (inp.duty.h - s.rotor.h) / p.t_tr,
            (inp.duty.v - s.rotor.v) / p.t_mr,
        ]
    }

    /// [`Model::derivative`] and [`Model::jacobian`] at one point, the shared terms evaluated
    /// once: the planner linearises each horizon block where its simulation of the block
    /// starts.
    pub fn linearize(&self, x: &[f64; 6], inp: &PlantInputs) -> Linearization {
        let pt = self.point_of(x);
        Linearization {
            derivative: self.derivative_at(x, inp, &pt),
            state: self.jacobian_at(x, inp, &pt),
            duty: self.duty_gain(),
        }
    }

    /// Jacobians of [`Model::derivative`]: `(d f / d x, d f / d duty)` (rows: the derivative of
    /// each state; columns: the states, or the duties `h`, `v`), by the chain rule. The planner
    /// linearises the plant along its predicted trajectory with these (finite differences would
    /// cost four times as many model evaluations).
    pub fn jacobian(&self, x: &[f64; 6], inp: &PlantInputs) -> ([[f64; 6]; 6], [[f64; 2]; 6]) {
        let a = self.jacobian_at(x, inp, &self.point_of(x));
        let g = self.duty_gain();
        let mut b = [[0.0; 2]; 6];
        b[4][0] = g.h;
        b[5][1] = g.v;
        (a, b)
    }

    /// `d f / d duty`'s only entries: the duties enter the rotor lags alone, `1 / T` each
    /// (rows 4 and 5, columns h and v); every other entry is zero.
    #[inline]
    pub fn duty_gain(&self) -> Axes<f64> {
        Axes::new(1.0 / self.p.t_tr, 1.0 / self.p.t_mr)
    }

    fn jacobian_at(&self, x: &[f64; 6], inp: &PlantInputs, pt: &Point) -> [[f64; 6]; 6] {
        let s = MomentumState::from_array(x);
        let p = &self.p;
        // d(clamped u)/du: the polynomials see the clamped input.
        let inside = |u: f64| if (-1.0..=1.0).contains(&u) { 1.0 } else { 0.0 };
        let (uh, uv) = (pt.u.h, pt.u.v);
        let (w_h, w_v) = (pt.w.h, pt.w.v);
        let dw_h = p.p_h1.eval_derivative(uh) * inside(s.rotor.h);
        let dw_v = p.p_v1.eval_derivative(uv) * inside(s.rotor.v);
        let f_h = p.kbal * p.p_h2.eval(w_h) * inp.thrust_scale.h;
        let df_h = p.kbal * p.p_h2.eval_derivative(w_h) * dw_h * inp.thrust_scale.h;
        let df_v = p.kbal * p.p_v2.eval_derivative(w_v) * dw_v * inp.thrust_scale.v;
        let (sv, cv, j_h) = (pt.sv, pt.cv, pt.j_h);
        let dj_h = 2.0 * (self.d - self.e) * sv * cv;
        let om_h = (s.momentum.h + p.j_mr * w_v * cv) / j_h;
        // Partials of the rates: Omega_h(a_v, H_h, u_vv), Omega_v(H_v, u_hh).
        let dom_h_dav = (-p.j_mr * w_v * sv - om_h * dj_h) / j_h;
        let dom_h_dhh = 1.0 / j_h;
        let dom_h_duv = p.j_mr * dw_v * cv / j_h;
        let dom_v_dhv = 1.0 / self.j_v;
        let dom_v_duh = p.j_tr * dw_h / self.j_v;
        let k = self.centrifugal;
        let cs = cv * sv;
        let mut a = [[0.0; 6]; 6];
        a[0][1] = dom_h_dav;
        a[0][2] = dom_h_dhh;
        a[0][5] = dom_h_duv;
        a[1][3] = dom_v_dhv;
        a[1][4] = dom_v_duh;
        a[2][1] = -f_h * p.l_t * sv - p.f_h * dom_h_dav;
        a[2][2] = -p.f_h * dom_h_dhh;
        a[2][4] = df_h * p.l_t * cv;
        a[2][5] = -p.f_h * dom_h_duv;
        a[3][1] = p.g * (-(self.a - self.b) * sv - self.c * cv)
            - k * (2.0 * om_h * dom_h_dav * cs + om_h * om_h * (cv * cv - sv * sv))
            - inp.pitch_load_per_cos * sv;
        a[3][2] = -k * 2.0 * om_h * dom_h_dhh * cs;
        a[3][3] = -p.f_v * dom_v_dhv;
        a[3][4] = -p.f_v * dom_v_duh;
        a[3][5] = df_v * p.l_m - k * 2.0 * om_h * dom_h_duv * cs;
        a[4][4] = -1.0 / p.t_tr;
        a[5][5] = -1.0 / p.t_mr;
        a
    }

    /// `f1(x1, x2)` of the control model (paper eq. 9); needs the main rotor speed for the
    /// gyroscopic term, hence the rotor state.
    #[inline]
    pub fn f1(&self, angle: Axes<f64>, rate: Axes<f64>, rotor: Axes<f64>) -> Axes<f64> {
        self.f1_at(rate, &self.point(angle.v, rotor))
    }

    /// [`Model::f1`] at the point of `angle.v` and the rotors.
    #[inline]
    fn f1_at(&self, rate: Axes<f64>, pt: &Point) -> Axes<f64> {
        let p = &self.p;
        let (w_v, sv, cv) = (pt.w.v, pt.sv, pt.cv);
        // sin(2 pitch) from the point's sine and cosine: no third transcendental a tick.
        let s2 = 2.0 * sv * cv;
        Axes::new(
            (-p.f_h * rate.h
                - p.j_mr * w_v * rate.v * sv
                - rate.h * rate.v * (self.d - self.e) * s2)
                / pt.j_h,
            (-p.f_v * rate.v + p.g * ((self.a - self.b) * cv - self.c * sv)
                - rate.h * rate.h * self.centrifugal * cv * sv)
                / self.j_v,
        )
    }

    /// The rotor reaction accelerations of eq. 7 that eq. 12 moves into the disturbance `d`:
    /// a rotor speeding up pushes the beam the other way. Known from the rotor state and the
    /// applied duty, so the observer can remove them from what the SMDO has to estimate.
    #[inline]
    pub fn rotor_reaction(&self, pitch: f64, rotor: Axes<f64>, duty: Axes<f64>) -> Axes<f64> {
        self.rotor_reaction_at(&self.point(pitch, rotor), duty)
    }

    #[inline]
    fn rotor_reaction_at(&self, pt: &Point, duty: Axes<f64>) -> Axes<f64> {
        let p = &self.p;
        let u = pt.u;
        Axes::new(
            p.j_mr / p.t_mr * (duty.v - u.v) * p.p_v1.eval_derivative(u.v) * pt.cv / pt.j_h,
            p.j_tr / p.t_tr * (duty.h - u.h) * p.p_h1.eval_derivative(u.h) / self.j_v,
        )
    }

    /// The angular accelerations of the full model at `x` under `inp`: the control model's
    /// `f1 + g1 rho1(x3)` plus the rotor reactions, which is the whole of it (eq. 5-7; tested).
    #[inline]
    pub fn angular_acceleration(&self, x: &RateState, inp: &PlantInputs) -> Axes<f64> {
        self.acceleration_terms(x, inp.duty)
            .total(inp.thrust_scale, inp.load_at(x.angle.v))
    }

    /// The terms of [`Model::angular_acceleration`] at `x` under `duty`, each evaluated once:
    /// a caller that needs them one by one as well (the observer's SMDO, the plan's output)
    /// gets the sum without evaluating the model twice.
    #[inline]
    pub fn acceleration_terms(&self, x: &RateState, duty: Axes<f64>) -> AccelerationTerms {
        self.acceleration_terms_at(x, duty, &self.point(x.angle.v, x.rotor))
    }

    /// [`Model::acceleration_terms`] at `x`'s point.
    #[inline]
    pub(crate) fn acceleration_terms_at(
        &self,
        x: &RateState,
        duty: Axes<f64>,
        pt: &Point,
    ) -> AccelerationTerms {
        AccelerationTerms {
            f1: self.f1_at(x.rate, pt),
            g1: self.g1_of(pt.cv, pt.j_h),
            thrust: self.thrust_of(pt.w),
            inertia: Axes::new(pt.j_h, self.j_v),
            reaction: self.rotor_reaction_at(pt, duty),
        }
    }

    /// Diagonal of `g1(x1)` (paper eq. 10), in 1/(kg m): angular acceleration per newton.
    #[inline]
    pub fn g1(&self, pitch: f64) -> Axes<f64> {
        let (s, c) = pitch.sin_cos();
        self.g1_of(c, self.j_h_of(s, c))
    }

    /// [`Model::g1`] from `cos(pitch)` and `J_h(pitch)`.
    #[inline]
    pub(crate) fn g1_of(&self, cos_pitch: f64, j_h: f64) -> Axes<f64> {
        Axes::new(self.p.l_t * cos_pitch / j_h, self.p.l_m / self.j_v)
    }

    /// Rotor time constants `(T_tr, T_mr)`; `g2 = diag(1/T)` and `f2 = -x3/T`.
    #[inline]
    pub fn rotor_time_constant(&self) -> Axes<f64> {
        Axes::new(self.p.t_tr, self.p.t_mr)
    }

    /// Zero-input rest pitch `atan2(A - B, C)`.
    pub fn rest_pitch(&self) -> f64 {
        (self.a - self.b).atan2(self.c)
    }

    /// Main thrust that holds the beam at `pitch` with no motion: `g((B - A) cos + C sin)/l_m`.
    pub fn hover_thrust(&self, pitch: f64) -> f64 {
        let (s, c) = pitch.sin_cos();
        self.p.g * ((self.b - self.a) * c + self.c * s) / self.p.l_m
    }

    /// Steady pitch for a constant main thrust (closed form of spec section 1), or `None`
    /// when the thrust exceeds what gravity can balance (the beam goes over the top).
    pub fn steady_pitch(&self, main_thrust: f64) -> Option<f64> {
        let r = main_thrust * self.p.l_m / (self.p.g * (self.a - self.b).hypot(self.c));
        (r.abs() <= 1.0).then(|| self.rest_pitch() + r.asin())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: f64, b: f64, rel: f64) -> bool {
        (a - b).abs() <= rel * b.abs().max(1e-12)
    }

    #[test]
    fn the_reaction_rate_is_the_rotor_share_of_the_rates() {
        let m = Model::default();
        for (pitch, rotor) in [
            (0.0, Axes::new(0.3, 0.8)),
            (-0.7, Axes::new(-0.5, 0.2)),
            (1.1, Axes::new(0.6, -0.9)),
        ] {
            let r = m.reaction_rate(pitch, rotor);
            let of_rates = m.rates(&MomentumState {
                angle: Axes::new(0.4, pitch),
                momentum: Axes::splat(0.0),
                rotor,
            });
            assert!(
                close(r.h, of_rates.h, 1e-12) && close(r.v, of_rates.v, 1e-12),
                "{r:?} {of_rates:?}"
            );
        }
    }

    #[test]
    fn derived_constants_match_spec() {
        let m = Model::default();
        for (got, want) in [
            (m.a, 0.0946875),
            (m.b, 0.11046),
            (m.c, 0.0117),
            (m.d, 0.00164493),
            (m.e, 0.0498816),
            (m.f, 0.00623063),
            (m.j_v, 0.0558794),
        ] {
            assert!(close(got, want, 1e-5), "got {got}, want {want}");
        }
    }

    #[test]
    fn rest_pitch_and_hover() {
        let m = Model::default();
        assert!((m.rest_pitch() - (-0.9326)).abs() < 1e-4);
        // Zero input: the derivative at the rest pitch vanishes.
        let x = MomentumState {
            angle: Axes::new(0.0, m.rest_pitch()),
            ..Default::default()
        };
        let inp = PlantInputs {
            duty: Axes::splat(0.0),
            thrust_scale: Axes::splat(1.0),
            load_torque: Axes::splat(0.0),
            pitch_load_per_cos: 0.0,
        };
        let dx = m.derivative(&x.to_array(), &inp);
        assert!(dx.iter().all(|d| d.abs() < 1e-12), "{dx:?}");
        assert!((m.hover_thrust(0.0) - 0.6447).abs() < 1e-3);
        // U_v ~ 0.80 holds a_v = 0.
        let u = 0.80;
        assert!((m.thrust(Axes::new(0.0, u)).v - m.hover_thrust(0.0)).abs() < 0.01);
    }

    #[test]
    fn sample_thrusts_match_spec() {
        let m = Model::default();
        let w = m.rotor_speed(Axes::splat(1.0));
        let f = m.thrust(Axes::splat(1.0));
        assert!(
            (w.v - 669.7).abs() < 0.1 && (w.h - 1601.3).abs() < 0.1,
            "{w:?}"
        );
        assert!(
            (f.v - 0.826).abs() < 1e-3 && (f.h - 0.232).abs() < 1e-3,
            "{f:?}"
        );
        assert!((m.thrust(Axes::new(0.75, 0.0)).h - 0.2326).abs() < 2e-4);
        assert!((m.thrust(Axes::new(0.9, 0.0)).h - 0.2270).abs() < 2e-4);
        assert!((m.thrust(Axes::new(-1.0, 0.0)).h - (-0.985)).abs() < 2e-3);
    }

    #[test]
    fn steady_pitch_table() {
        let m = Model::default();
        for (u, want) in [
            (0.5, -0.356),
            (0.6, -0.195),
            (0.7, -0.083),
            (0.8, -0.005),
            (0.9, 0.116),
        ] {
            let a = m.steady_pitch(m.thrust(Axes::new(0.0, u)).v).unwrap();
            assert!((a - want).abs() < 2e-3, "u={u}: {a} vs {want}");
        }
        assert!(m.steady_pitch(m.thrust(Axes::new(0.0, 0.999)).v).is_none());
    }

    #[test]
    fn thrust_slope_matches_finite_difference() {
        let m = Model::default();
        for u in [-0.9, -0.3, 0.1, 0.5, 0.85] {
            let h = 1e-6;
            let fd = (m.thrust(Axes::splat(u + h)) - m.thrust(Axes::splat(u - h))) / (2.0 * h);
            let j = m.thrust_slope(Axes::splat(u));
            assert!((fd.h - j.h).abs() < 1e-6 && (fd.v - j.v).abs() < 1e-6);
        }
    }

    #[test]
    fn jacobian_matches_finite_differences() {
        let m = Model::default();
        let x = [0.3, -0.25, 0.004, -0.002, 0.35, 0.8];
        let inp = PlantInputs {
            duty: Axes::new(0.2, 0.9),
            thrust_scale: Axes::new(1.0, 0.9),
            load_torque: Axes::splat(0.0),
            pitch_load_per_cos: -0.02,
        };
        let (a, b) = m.jacobian(&x, &inp);
        let f0 = m.derivative(&x, &inp);
        let h = 1e-7;
        for j in 0..6 {
            let mut xp = x;
            xp[j] += h;
            let f = m.derivative(&xp, &inp);
            for i in 0..6 {
                let fd = (f[i] - f0[i]) / h;
                assert!(
                    (fd - a[i][j]).abs() < 1e-5 * (1.0 + fd.abs()),
                    "A[{i}][{j}]: {} vs {fd}",
                    a[i][j]
                );
            }
        }
        for (j, d) in [Axes::new(h, 0.0), Axes::new(0.0, h)]
            .into_iter()
            .enumerate()
        {
            let f = m.derivative(
                &x,
                &PlantInputs {
                    duty: inp.duty + d,
                    ..inp
                },
            );
            for i in 0..6 {
                let fd = (f[i] - f0[i]) / h;
                assert!(
                    (fd - b[i][j]).abs() < 1e-5 * (1.0 + fd.abs()),
                    "B[{i}][{j}]"
                );
            }
        }
    }

    /// The linearisation the planner takes at each horizon block is the derivative and the
    /// Jacobians evaluated on their own, bit for bit, over states inside and outside the
    /// rotors' clamp; the duty's input matrix has no entry but the duty gains.
    #[test]
    fn linearize_is_derivative_and_jacobian_bit_for_bit() {
        let m = Model::default();
        for (i, x) in [
            [0.3, -0.25, 0.004, -0.002, 0.35, 0.8],
            [-1.2, 1.1, -0.03, 0.02, -1.3, 1.2],
            [0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
        ]
        .into_iter()
        .enumerate()
        {
            let inp = PlantInputs {
                duty: Axes::new(0.2, -0.4 * i as f64),
                thrust_scale: Axes::new(1.0, 0.8),
                load_torque: Axes::new(0.001, -0.002),
                pitch_load_per_cos: 0.01 * i as f64,
            };
            let lin = m.linearize(&x, &inp);
            let (a, b) = m.jacobian(&x, &inp);
            assert_eq!(
                lin.derivative.map(f64::to_bits),
                m.derivative(&x, &inp).map(f64::to_bits)
            );
            for r in 0..6 {
                assert_eq!(lin.state[r].map(f64::to_bits), a[r].map(f64::to_bits));
                let want = match r {
                    4 => [lin.duty.h, 0.0],
                    5 => [0.0, lin.duty.v],
                    _ => [0.0, 0.0],
                };
                assert_eq!(b[r], want, "B row {r}");
            }
        }
    }

    /// The control model plus the rotor reactions is the momentum-form model: its rates'
    /// derivative, by finite differences, is `angular_acceleration`.
    #[test]
    fn angular_acceleration_is_the_rates_derivative() {
        let m = Model::default();
        let x = RateState {
            angle: Axes::new(0.3, -0.25),
            rate: Axes::new(0.4, -0.3),
            rotor: Axes::new(0.35, 0.8),
        };
        let inp = PlantInputs {
            duty: Axes::new(-0.4, 1.0),
            thrust_scale: Axes::new(1.0, 0.8),
            load_torque: Axes::new(0.0, -0.01),
            pitch_load_per_cos: 0.015,
        };
        let xm = m.momentum_state(&x).to_array();
        let h = 1e-6;
        let d = m.derivative(&xm, &inp);
        let mut xp = xm;
        for i in 0..6 {
            xp[i] += h * d[i];
        }
        let rate_p = m.rates(&MomentumState::from_array(&xp));
        let fd = (rate_p - x.rate) / h;
        let a = m.angular_acceleration(&x, &inp);
        assert!(
            (fd.h - a.h).abs() < 1e-4 && (fd.v - a.v).abs() < 1e-4,
            "{fd:?} vs {a:?}"
        );
    }

    #[test]
    fn momentum_rate_roundtrip() {
        let m = Model::default();
        let r = RateState {
            angle: Axes::new(0.3, -0.2),
            rate: Axes::new(0.1, -0.4),
            rotor: Axes::new(0.2, 0.7),
        };
        let back = m.rate_state(&m.momentum_state(&r));
        assert!((back.rate.h - r.rate.h).abs() < 1e-12 && (back.rate.v - r.rate.v).abs() < 1e-12);
    }
}
