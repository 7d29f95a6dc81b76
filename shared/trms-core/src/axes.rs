//! A value per axis: `h` is yaw (horizontal plane, tail rotor), `v` is pitch (vertical plane,
//! main rotor). Using a named pair instead of `[f64; 2]` makes it impossible to swap the axes
//! by indexing with the wrong constant.

use serde::{Deserialize, Serialize};

/// One value for the yaw axis (`h`) and one for the pitch axis (`v`).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[repr(C)]
#[serde(deny_unknown_fields)]
pub struct Axes<T> {
    /// Yaw / horizontal axis (tail rotor).
    pub h: T,
    /// Pitch / vertical axis (main rotor).
    pub v: T,
}

impl<T: Copy> Axes<T> {
    pub const fn new(h: T, v: T) -> Self {
        Self { h, v }
    }
    pub const fn splat(x: T) -> Self {
        Self { h: x, v: x }
    }
    pub fn map<U>(self, f: impl Fn(T) -> U) -> Axes<U> {
        Axes {
            h: f(self.h),
            v: f(self.v),
        }
    }
    pub fn zip<U: Copy, R>(self, o: Axes<U>, f: impl Fn(T, U) -> R) -> Axes<R> {
        Axes {
            h: f(self.h, o.h),
            v: f(self.v, o.v),
        }
    }
}

impl Axes<f64> {
    pub fn is_finite(&self) -> bool {
        self.h.is_finite() && self.v.is_finite()
    }
}

macro_rules! axes_op {
    ($tr:ident, $f:ident, $op:tt) => {
        impl std::ops::$tr for Axes<f64> {
            type Output = Axes<f64>;
            #[inline]
            fn $f(self, o: Self) -> Self {
                Axes { h: self.h $op o.h, v: self.v $op o.v }
            }
        }
        impl std::ops::$tr<f64> for Axes<f64> {
            type Output = Axes<f64>;
            #[inline]
            fn $f(self, o: f64) -> Self {
                Axes { h: self.h $op o, v: self.v $op o }
            }
        }
    };
}
axes_op!(Add, add, +);
axes_op!(Sub, sub, -);
axes_op!(Mul, mul, *);
axes_op!(Div, div, /);

impl std::ops::Neg for Axes<f64> {
    type Output = Axes<f64>;
    #[inline]
    fn neg(self) -> Self {
        Axes {
            h: -self.h,
            v: -self.v,
        }
    }
}
