//! The physical parameter set of a TRMS rig.
//!
//! Parameters are data: a lab whose rig differs (other arm lengths, time constants or fitted
//! polynomials) loads its own set from TOML. The default is the set "feedback-33-007" from the
//! Feedback Instruments manual 33-007-4M5 as reproduced in N. H. Nghia, "Modelling, simulation,
//! and calibration of twin rotor MIMO system", MSc thesis, UPC Barcelona 2007 (Table 2.1).

use serde::{Deserialize, Serialize};
use thiserror::Error;

/// Highest polynomial degree a parameter file may use (the default set goes up to 6).
pub const MAX_POLY_DEGREE: usize = 7;

/// A polynomial with fixed-size storage. In TOML it is written as a list of coefficients
/// from the highest degree down to the constant term, the way the rig manuals print them.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "Vec<f64>", into = "Vec<f64>")]
pub struct Polynomial {
    /// Coefficients, index = power. Unused high powers are zero.
    ascending: [f64; MAX_POLY_DEGREE + 1],
}

impl Polynomial {
    /// From coefficients highest degree first, as printed in the manuals.
    pub fn from_descending(c: &[f64]) -> Result<Self, ParamsError> {
        if c.is_empty() || c.len() > MAX_POLY_DEGREE + 1 {
            return Err(ParamsError::PolynomialLength(c.len()));
        }
        if let Some(x) = c.iter().find(|x| !x.is_finite()) {
            return Err(ParamsError::NonFinite(format!(
                "polynomial coefficient {x}"
            )));
        }
        let mut ascending = [0.0; MAX_POLY_DEGREE + 1];
        for (i, &x) in c.iter().rev().enumerate() {
            ascending[i] = x;
        }
        Ok(Self { ascending })
    }

    /// Horner evaluation.
    #[inline]
    pub fn eval(&self, x: f64) -> f64 {
        self.ascending.iter().rev().fold(0.0, |acc, &c| acc * x + c)
    }

    /// First derivative, by Horner on the differentiated coefficients.
    #[inline]
    pub fn eval_derivative(&self, x: f64) -> f64 {
        let mut acc = 0.0;
        for p in (1..=MAX_POLY_DEGREE).rev() {
            acc = acc * x + p as f64 * self.ascending[p];
        }
        acc
    }
}

impl TryFrom<Vec<f64>> for Polynomial {
    type Error = ParamsError;
    fn try_from(v: Vec<f64>) -> Result<Self, Self::Error> {
        Self::from_descending(&v)
    }
}

impl From<Polynomial> for Vec<f64> {
    fn from(p: Polynomial) -> Self {
        let deg = p.ascending.iter().rposition(|&c| c != 0.0).unwrap_or(0);
        p.ascending[..=deg].iter().rev().copied().collect()
    }
}

/// Which coefficient multiplies `Omega_h^2 cos(a_v) sin(a_v)` in the pitch momentum equation.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum CentrifugalCoefficient {
    /// `A + B + C`, exactly as the paper (and the Feedback manual) print it. Dimensionally odd
    /// (kg m where kg m^2 is needed), kept because it is what the model says.
    #[default]
    Paper,
    /// `E - D`, the coefficient a Lagrangian derivation gives; with it, frictionless two-axis
    /// motion conserves energy.
    Lagrangian,
}

/// Physical parameters. All SI units: m, kg, kg m^2, s, N m s/rad.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Params {
    /// Gravitational acceleration, m/s^2.
    pub g: f64,
    /// Length of the main part of the beam, m.
    pub l_m: f64,
    /// Length of the tail part of the beam, m.
    pub l_t: f64,
    /// Length of the counter-weight beam, m.
    pub l_b: f64,
    /// Distance of the counter-weight from the pivot, m.
    pub l_cb: f64,
    /// Radius of the main shield, m.
    pub r_ms: f64,
    /// Radius of the tail shield, m.
    pub r_ts: f64,
    /// Mass of the main DC motor with main rotor, kg.
    pub m_mr: f64,
    /// Mass of the main part of the beam, kg.
    pub m_m: f64,
    /// Mass of the tail motor with tail rotor, kg.
    pub m_tr: f64,
    /// Mass of the tail part of the beam, kg.
    pub m_t: f64,
    /// Mass of the counter-weight, kg.
    pub m_cb: f64,
    /// Mass of the counter-weight beam, kg.
    pub m_b: f64,
    /// Mass of the main shield, kg.
    pub m_ms: f64,
    /// Mass of the tail shield, kg.
    pub m_ts: f64,
    /// Moment of inertia of the tail rotor, kg m^2.
    pub j_tr: f64,
    /// Moment of inertia of the main rotor, kg m^2.
    pub j_mr: f64,
    /// Viscous friction of the pitch axis, N m s/rad.
    pub f_v: f64,
    /// Viscous friction of the yaw axis, N m s/rad.
    pub f_h: f64,
    /// Main rotor time constant, s.
    pub t_mr: f64,
    /// Tail rotor time constant, s.
    pub t_tr: f64,
    /// Balance scale: the thrust polynomials give balance counts; `kbal` turns them into N.
    pub kbal: f64,
    /// Main rotor speed (rad/s) as a function of the filtered input.
    pub p_v1: Polynomial,
    /// Main rotor thrust (balance counts) as a function of rotor speed.
    pub p_v2: Polynomial,
    /// Tail rotor speed (rad/s) as a function of the filtered input.
    pub p_h1: Polynomial,
    /// Tail rotor thrust (balance counts) as a function of rotor speed.
    pub p_h2: Polynomial,
    /// Coefficient of the centrifugal term in the pitch equation.
    pub centrifugal: CentrifugalCoefficient,
}

impl Default for Params {
    fn default() -> Self {
        Self::feedback_33_007()
    }
}

/// Defines [`ParamsOverride`] from the list of [`Params`]' fields, so the two cannot drift apart
/// (a test checks that the list covers every field).
macro_rules! params_override {
    ($($field:ident: $ty:ty),* $(,)?) => {
        /// Some of the parameters, each optional: the `[model]` section, what the observer and
        /// the controller believe where it differs from the simulated truth (`[plant]`).
        #[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
        #[serde(deny_unknown_fields, default)]
        pub struct ParamsOverride {
            $(
                #[serde(skip_serializing_if = "Option::is_none")]
                pub $field: Option<$ty>,
            )*
        }

        impl ParamsOverride {
            /// `base` with every parameter this sets replaced.
            pub fn apply(&self, base: &Params) -> Params {
                let mut p = *base;
                $(
                    if let Some(v) = self.$field {
                        p.$field = v;
                    }
                )*
                p
            }

            /// Sets every parameter to `p`'s value.
            pub fn all(p: &Params) -> Self {
                Self { $($field: Some(p.$field),)* }
            }

            /// True when nothing is overridden (the model is the truth).
            pub fn is_empty(&self) -> bool {
                true $(&& self.$field.is_none())*
            }
        }
    };
}

params_override!(
    g: f64,
    l_m: f64,
    l_t: f64,
    l_b: f64,
    l_cb: f64,
    r_ms: f64,
    r_ts: f64,
    m_mr: f64,
    m_m: f64,
    m_tr: f64,
    m_t: f64,
    m_cb: f64,
    m_b: f64,
    m_ms: f64,
    m_ts: f64,
    j_tr: f64,
    j_mr: f64,
    f_v: f64,
    f_h: f64,
    t_mr: f64,
    t_tr: f64,
    kbal: f64,
    p_v1: Polynomial,
    p_v2: Polynomial,
    p_h1: Polynomial,
    p_h2: Polynomial,
    centrifugal: CentrifugalCoefficient,
);

#[derive(Debug, Error, PartialEq)]
pub enum ParamsError {
    #[error("parameter `{name}` must be positive, got {value}")]
    NotPositive { name: &'static str, value: f64 },
    #[error("parameter `{name}` must not be negative, got {value}")]
    Negative { name: &'static str, value: f64 },
    #[error("a polynomial needs 1 to {max} coefficients, got {0}", max = MAX_POLY_DEGREE + 1)]
    PolynomialLength(usize),
    #[error("non-finite value: {0}")]
    NonFinite(String),
}

impl Params {
    /// The default parameter set (see the module doc for its source).
    pub fn feedback_33_007() -> Self {
        let poly = |c: &[f64]| Polynomial::from_descending(c).expect("built-in polynomial");
        Self {
            g: 9.81,
            l_m: 0.24,
            l_t: 0.25,
            l_b: 0.26,
            l_cb: 0.13,
            r_ms: 0.155,
            r_ts: 0.10,
            m_mr: 0.228,
            m_m: 0.0145,
            m_tr: 0.206,
            m_t: 0.0155,
            m_cb: 0.068,
            m_b: 0.022,
            m_ms: 0.225,
            m_ts: 0.165,
            j_tr: 1.6543e-5,
            j_mr: 2.65e-5,
            f_v: 0.00545371,
            f_h: 0.0095,
            t_mr: 1.432,
            t_tr: 0.3842,
            kbal: 5.0 / (2.895 * 2048.0),
            p_v1: poly(&[90.99, 599.73, -129.26, -1238.64, 63.45, 1283.41, 0.0]),
            p_v2: poly(&[-3.48e-12, 1.09e-9, 4.123e-6, -1.632e-4, 9.544e-2, 0.0]),
            p_h1: poly(&[2020.0, -194.69, -4283.15, 262.27, 3796.83, 0.0]),
            p_h2: poly(&[-3e-14, -1.595e-11, 2.511e-7, -1.808e-4, 0.0801, 0.0]),
            centrifugal: CentrifugalCoefficient::Paper,
        }
    }

    /// Rejects what would make the model meaningless: non-positive lengths, masses, inertias,
    /// time constants or scales, negative friction, non-finite numbers.
    pub fn validate(&self) -> Result<(), ParamsError> {
        let positive: [(&'static str, f64); 20] = [
            ("g", self.g),
            ("l_m", self.l_m),
            ("l_t", self.l_t),
            ("l_b", self.l_b),
            ("l_cb", self.l_cb),
            ("r_ms", self.r_ms),
            ("r_ts", self.r_ts),
            ("m_mr", self.m_mr),
            ("m_m", self.m_m),
            ("m_tr", self.m_tr),
            ("m_t", self.m_t),
            ("m_cb", self.m_cb),
            ("m_b", self.m_b),
            ("m_ms", self.m_ms),
            ("m_ts", self.m_ts),
            ("j_tr", self.j_tr),
            ("j_mr", self.j_mr),
            ("t_mr", self.t_mr),
            ("t_tr", self.t_tr),
            ("kbal", self.kbal),
        ];
        for (name, value) in positive {
            if !value.is_finite() {
                return Err(ParamsError::NonFinite(format!(
                    "parameter `{name}` = {value}"
                )));
            }
            if value <= 0.0 {
                return Err(ParamsError::NotPositive { name, value });
            }
        }
        for (name, value) in [("f_v", self.f_v), ("f_h", self.f_h)] {
            if !value.is_finite() {
                return Err(ParamsError::NonFinite(format!(
                    "parameter `{name}` = {value}"
                )));
            }
            if value < 0.0 {
                return Err(ParamsError::Negative { name, value });
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A parameter set that differs from the default in every field.
    fn everything_different() -> Params {
        let d = Params::default();
        let poly = |c: &[f64]| Polynomial::from_descending(c).unwrap();
        Params {
            g: d.g * 1.1,
            l_m: d.l_m * 1.1,
            l_t: d.l_t * 1.1,
            l_b: d.l_b * 1.1,
            l_cb: d.l_cb * 1.1,
            r_ms: d.r_ms * 1.1,
            r_ts: d.r_ts * 1.1,
            m_mr: d.m_mr * 1.1,
            m_m: d.m_m * 1.1,
            m_tr: d.m_tr * 1.1,
            m_t: d.m_t * 1.1,
            m_cb: d.m_cb * 1.1,
            m_b: d.m_b * 1.1,
            m_ms: d.m_ms * 1.1,
            m_ts: d.m_ts * 1.1,
            j_tr: d.j_tr * 1.1,
            j_mr: d.j_mr * 1.1,
            f_v: d.f_v * 1.1,
            f_h: d.f_h * 1.1,
            t_mr: d.t_mr * 1.1,
            t_tr: d.t_tr * 1.1,
            kbal: d.kbal * 1.1,
            p_v1: poly(&[1.0, 2.0]),
            p_v2: poly(&[3.0, 4.0]),
            p_h1: poly(&[5.0, 6.0]),
            p_h2: poly(&[7.0, 8.0]),
            centrifugal: CentrifugalCoefficient::Lagrangian,
        }
    }

    #[test]
    fn an_override_of_everything_covers_every_field() {
        let other = everything_different();
        assert_eq!(ParamsOverride::all(&other).apply(&Params::default()), other);
        assert_eq!(
            ParamsOverride::all(&Params::default()).apply(&other),
            Params::default()
        );
        assert!(ParamsOverride::default().is_empty());
        assert!(!ParamsOverride::all(&other).is_empty());
        assert_eq!(ParamsOverride::default().apply(&other), other);
    }

    #[test]
    fn an_override_sets_only_its_keys() {
        let o: ParamsOverride = toml::from_str("t_mr = 1.0\nkbal = 0.001\n").unwrap();
        let p = o.apply(&Params::default());
        assert_eq!((p.t_mr, p.kbal), (1.0, 0.001));
        assert_eq!(p.t_tr, Params::default().t_tr);
        let e = toml::from_str::<ParamsOverride>("t_mrr = 1.0\n").unwrap_err();
        assert!(e.to_string().contains("t_mrr"), "{e}");
    }
}
