//! Exact zero-order-hold discretisation of small linear filters.
//!
//! The SMDO's 4th-order low-pass (paper eq. 27-28) and the reference prefilter are linear
//! and driven by signals that are constant over a sample, so their discrete form
//! `w[k+1] = Ad w[k] + Bd v[k]` is exact: `Ad = exp(A T)`, `Bd = A^-1 (Ad - I) B`. Computed once
//! at construction (nalgebra's matrix exponential), then each step is a fixed-size product.

use nalgebra::{Const, DimMin, SMatrix, SVector};
use thiserror::Error;

#[derive(Debug, Error, PartialEq)]
pub enum LtiError {
    #[error(
        "the filter's state matrix is singular; it has an integrator and no exact ZOH form here"
    )]
    Singular,
    #[error("sample time must be positive and finite, got {0}")]
    BadSampleTime(f64),
}

/// A discretised single-input linear system with `N` states.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DiscreteLti<const N: usize> {
    pub ad: SMatrix<f64, N, N>,
    pub bd: SVector<f64, N>,
}

impl<const N: usize> DiscreteLti<N>
where
    Const<N>: DimMin<Const<N>, Output = Const<N>>,
{
    pub fn zoh(a: SMatrix<f64, N, N>, b: SVector<f64, N>, dt: f64) -> Result<Self, LtiError> {
        if !(dt.is_finite() && dt > 0.0) {
            return Err(LtiError::BadSampleTime(dt));
        }
        let ad = (a * dt).exp();
        let a_inv = a.try_inverse().ok_or(LtiError::Singular)?;
        let bd = a_inv * (ad - SMatrix::<f64, N, N>::identity()) * b;
        Ok(Self { ad, bd })
    }
}

impl<const N: usize> DiscreteLti<N> {
    #[inline]
    pub fn step(&self, x: &mut SVector<f64, N>, input: f64) {
        *x = self.ad * *x + self.bd * input;
    }
}

/// State-space form of `1 / (gamma s + 1)^4` (paper eq. 28, with the OCR's spurious fifth input
/// entry removed): companion matrix, output = first state.
pub fn fourth_order_lowpass(gamma: f64) -> (SMatrix<f64, 4, 4>, SVector<f64, 4>) {
    let g = gamma;
    let a = SMatrix::<f64, 4, 4>::from_row_slice(&[
        0.0,
        1.0,
        0.0,
        0.0,
        0.0,
        0.0,
        1.0,
        0.0,
        0.0,
        0.0,
        0.0,
        1.0,
        -1.0 / g.powi(4),
        -4.0 / g.powi(3),
        -6.0 / g.powi(2),
        -4.0 / g,
    ]);
    let b = SVector::<f64, 4>::new(0.0, 0.0, 0.0, 1.0 / g.powi(4));
    (a, b)
}

/// Critically damped second-order low-pass `w^2 / (s + w)^2` in phase-variable form; the
/// states are the output and its derivative (a linear differentiator of the input).
pub fn second_order_lowpass(omega: f64) -> (SMatrix<f64, 2, 2>, SVector<f64, 2>) {
    let w = omega;
    let a = SMatrix::<f64, 2, 2>::from_row_slice(&[0.0, 1.0, -w * w, -2.0 * w]);
    let b = SVector::<f64, 2>::new(0.0, w * w);
    (a, b)
}

/// Critically damped third-order model `w^3 / (s + w)^3` in phase-variable form; the states are
/// the output and its first two derivatives, which is what a twice-differentiable reference needs.
pub fn third_order_prefilter(omega: f64) -> (SMatrix<f64, 3, 3>, SVector<f64, 3>) {
    let w = omega;
    let a = SMatrix::<f64, 3, 3>::from_row_slice(&[
        0.0,
        1.0,
        0.0,
        0.0,
        0.0,
        1.0,
        -w.powi(3),
        -3.0 * w.powi(2),
        -3.0 * w,
    ]);
    let b = SVector::<f64, 3>::new(0.0, 0.0, w.powi(3));
    (a, b)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lowpass_has_unit_dc_gain() {
        let (a, b) = fourth_order_lowpass(0.05);
        let f = DiscreteLti::zoh(a, b, 1e-3).unwrap();
        let mut x = SVector::<f64, 4>::zeros();
        for _ in 0..20_000 {
            f.step(&mut x, 2.5);
        }
        assert!((x[0] - 2.5).abs() < 1e-9, "{}", x[0]);
        // Static gain of the discrete system: (I - Ad)^-1 Bd, first entry.
        let dc = ((SMatrix::<f64, 4, 4>::identity() - f.ad)
            .try_inverse()
            .unwrap()
            * f.bd)[0];
        assert!((dc - 1.0).abs() < 1e-9, "{dc}");
    }

    #[test]
    fn lowpass_step_matches_analytic() {
        // Step response of 1/(g s + 1)^4: 1 - e^{-t/g} (1 + t/g + (t/g)^2/2 + (t/g)^3/6).
        let g = 0.08;
        let dt = 1e-3;
        let (a, b) = fourth_order_lowpass(g);
        let f = DiscreteLti::zoh(a, b, dt).unwrap();
        let mut x = SVector::<f64, 4>::zeros();
        let mut worst: f64 = 0.0;
        for k in 1..=2000 {
            f.step(&mut x, 1.0);
            let tau = k as f64 * dt / g;
            let y = 1.0 - (-tau).exp() * (1.0 + tau + tau * tau / 2.0 + tau.powi(3) / 6.0);
            worst = worst.max((x[0] - y).abs());
        }
        // Exact discretisation: only rounding error remains.
        assert!(worst < 1e-10, "worst deviation {worst}");
    }

    #[test]
    fn prefilter_tracks_a_step_with_derivatives() {
        let (a, b) = third_order_prefilter(2.0);
        let f = DiscreteLti::zoh(a, b, 1e-3).unwrap();
        let mut x = SVector::<f64, 3>::zeros();
        for _ in 0..10_000 {
            f.step(&mut x, 0.5);
        }
        assert!((x[0] - 0.5).abs() < 1e-6 && x[1].abs() < 1e-6 && x[2].abs() < 1e-6);
    }

    #[test]
    fn rejects_bad_sample_time() {
        let (a, b) = fourth_order_lowpass(0.05);
        assert_eq!(
            DiscreteLti::zoh(a, b, 0.0).unwrap_err(),
            LtiError::BadSampleTime(0.0)
        );
    }
}
