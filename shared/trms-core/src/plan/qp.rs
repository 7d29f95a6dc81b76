//! A small dense box-constrained quadratic program, `min 1/2 z'Hz + g'z, lo <= z <= hi`, solved
//! by projected Newton iterations (Bertsekas 1982): fix the variables at a bound whose
//! gradient pushes outward, take the Newton step on the others (Cholesky of their block of
//! `H`), project it onto the box and halve it until the objective decreases.
//!
//! Fixed-size storage and a caller-chosen number of iterations, one per call of
//! [`BoxQp::iterate`], so the planner can spread a solve over control ticks with a bounded cost
//! per tick. `H` must be symmetric positive definite (the planner's duty-rate penalty makes
//! it so); an iteration that cannot factor its block stops the solve where it is.

// Small dense linear algebra reads best with explicit indices.
#![allow(clippy::needless_range_loop)]

/// The problem and the iterate. `N` variables.
#[derive(Debug, Clone)]
pub struct BoxQp<const N: usize> {
    pub h: [[f64; N]; N],
    pub g: [f64; N],
    pub lo: [f64; N],
    pub hi: [f64; N],
    /// The iterate, always inside the box.
    pub z: [f64; N],
    /// Set when an iteration made no progress: later iterations return at once.
    pub done: bool,
    // Scratch for the free block and its factor, kept here so an iteration allocates nothing.
    free: [usize; N],
    chol: [[f64; N]; N],
    step: [f64; N],
    /// How many variables `chol` is the factor of (the first `factored` of `free`), if it is
    /// one of this solve's: `H` is fixed during a solve, so an iteration whose free set is the
    /// last one's has its factor already.
    factored: Option<usize>,
}

impl<const N: usize> Default for BoxQp<N> {
    fn default() -> Self {
        Self {
            h: [[0.0; N]; N],
            g: [0.0; N],
            lo: [0.0; N],
            hi: [0.0; N],
            z: [0.0; N],
            done: false,
            free: [0; N],
            chol: [[0.0; N]; N],
            step: [0.0; N],
            factored: None,
        }
    }
}

impl<const N: usize> BoxQp<N> {
    /// Starts a solve from `z = 0` projected onto the box (the problems here are in increments,
    /// so 0 is "no change").
    pub fn start(&mut self) {
        for i in 0..N {
            self.z[i] = 0.0f64.clamp(self.lo[i], self.hi[i]);
        }
        self.done = false;
        // The caller may have changed `H` since the last solve.
        self.factored = None;
    }

    /// Objective at `z`.
    pub fn objective(&self, z: &[f64; N]) -> f64 {
        let hz = self.h_times(z, [0.0; N]);
        let mut f = 0.0;
        for i in 0..N {
            f += z[i] * (0.5 * hz[i] + self.g[i]);
        }
        f
    }

    /// `acc + H z`, each row summed in the order of `j`. Column by column (an update of all
    /// rows at once, which vectorises): `H` is symmetric, so column `j` is row `j`, and the
    /// result is bit for bit the row-by-row dot products'.
    #[inline]
    fn h_times(&self, z: &[f64; N], mut acc: [f64; N]) -> [f64; N] {
        for j in 0..N {
            let zj = z[j];
            for (a, h) in acc.iter_mut().zip(&self.h[j]) {
                *a += h * zj;
            }
        }
        acc
    }

    /// One projected Newton iteration.
    pub fn iterate(&mut self) {
        if self.done {
            return;
        }
        let grad = self.h_times(&self.z, self.g);
        // The free set: variables not held at a bound by their gradient.
        let mut nf = 0;
        let mut same = true;
        for i in 0..N {
            let at_lo = self.z[i] <= self.lo[i] + 1e-12 && grad[i] > 0.0;
            let at_hi = self.z[i] >= self.hi[i] - 1e-12 && grad[i] < 0.0;
            if !(at_lo || at_hi) {
                same &= self.free[nf] == i;
                self.free[nf] = i;
                nf += 1;
            }
        }
        let factored = same && self.factored == Some(nf);
        if nf == 0 || !(factored || self.factor(nf)) {
            self.factored = None;
            self.done = true;
            return;
        }
        self.factored = Some(nf);
        // Newton step on the free block: L L' d = -grad_F.
        for a in 0..nf {
            let mut s = -grad[self.free[a]];
            for b in 0..a {
                s -= self.chol[a][b] * self.step[b];
            }
            self.step[a] = s / self.chol[a][a];
        }
        for a in (0..nf).rev() {
            let mut s = self.step[a];
            for b in a + 1..nf {
                s -= self.chol[b][a] * self.step[b];
            }
            self.step[a] = s / self.chol[a][a];
        }
        let f0 = self.objective(&self.z);
        let mut alpha = 1.0;
        for _ in 0..10 {
            let mut trial = self.z;
            for a in 0..nf {
                let i = self.free[a];
                trial[i] = (self.z[i] + alpha * self.step[a]).clamp(self.lo[i], self.hi[i]);
            }
            if self.objective(&trial) < f0 - 1e-15 * (1.0 + f0.abs()) {
                self.z = trial;
                return;
            }
            alpha *= 0.5;
        }
        self.done = true;
    }

    /// Cholesky factor of the free block into `chol` (lower triangle); false if not positive.
    fn factor(&mut self, nf: usize) -> bool {
        for a in 0..nf {
            for b in 0..=a {
                let mut s = self.h[self.free[a]][self.free[b]];
                for c in 0..b {
                    s -= self.chol[a][c] * self.chol[b][c];
                }
                if a == b {
                    if s <= 0.0 || !s.is_finite() {
                        return false;
                    }
                    self.chol[a][a] = s.sqrt();
                } else {
                    self.chol[a][b] = s / self.chol[b][b];
                }
            }
        }
        true
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A 3-variable problem whose solution is known: unconstrained minimum (1, -2, 3), the
    /// box cuts the last at 2 and the second at -1.
    #[test]
    fn finds_the_constrained_minimum() {
        let mut q = BoxQp::<3> {
            h: [[2.0, 0.5, 0.0], [0.5, 1.0, 0.0], [0.0, 0.0, 4.0]],
            ..Default::default()
        };
        let x_star = [1.0, -2.0, 3.0];
        for i in 0..3 {
            q.g[i] = -(0..3).map(|j| q.h[i][j] * x_star[j]).sum::<f64>();
        }
        q.lo = [-10.0, -1.0, -10.0];
        q.hi = [10.0, 10.0, 2.0];
        q.start();
        for _ in 0..10 {
            q.iterate();
        }
        // z2 and z3 held at their bounds (their gradients push outward there), z1 minimises
        // 2 z1 + 0.5 z2 + g1 = 0: 0.75.
        assert!((q.z[0] - 0.75).abs() < 1e-9, "{:?}", q.z);
        assert_eq!(q.z[1], -1.0);
        assert_eq!(q.z[2], 2.0);
    }

    /// `H z` column by column is bit for bit the row-by-row dot products.
    #[test]
    fn h_times_is_the_row_dot_products_bit_for_bit() {
        let mut q = BoxQp::<5>::default();
        for i in 0..5 {
            for j in i..5 {
                let v = ((i * 7 + j * 3) as f64).sin() / 3.0 + if i == j { 2.0 } else { 0.0 };
                q.h[i][j] = v;
                q.h[j][i] = v;
            }
            q.g[i] = (i as f64).cos();
        }
        let z: [f64; 5] = std::array::from_fn(|i| 0.1 * i as f64 - 0.17);
        let got = q.h_times(&z, q.g);
        for i in 0..5 {
            let mut s = q.g[i];
            for j in 0..5 {
                s += q.h[i][j] * z[j];
            }
            assert_eq!(got[i].to_bits(), s.to_bits(), "row {i}");
        }
    }

    /// A problem whose box binds some variables and not others.
    fn boxed(n_shift: f64) -> BoxQp<6> {
        let mut q = BoxQp::<6>::default();
        for i in 0..6 {
            for j in i..6 {
                let v =
                    ((i * 5 + j * 2) as f64 + n_shift).sin() / 4.0 + if i == j { 2.0 } else { 0.0 };
                q.h[i][j] = v;
                q.h[j][i] = v;
            }
            q.g[i] = 3.0 * (i as f64 + n_shift).cos();
            q.lo[i] = -0.4;
            q.hi[i] = 0.3;
        }
        q
    }

    /// Reusing the last iteration's factor where the free set is the same is bit for bit
    /// factoring afresh every iteration; a new solve after `H` changed factors it again.
    #[test]
    fn a_kept_factor_is_the_fresh_one() {
        let (mut kept, mut fresh) = (boxed(0.0), boxed(0.0));
        kept.start();
        fresh.start();
        let mut reused = 0;
        for _ in 0..8 {
            reused += usize::from(kept.factored.is_some());
            kept.iterate();
            fresh.factored = None;
            fresh.iterate();
            assert_eq!(kept.z.map(f64::to_bits), fresh.z.map(f64::to_bits));
        }
        assert!(reused > 0, "no iteration kept its factor");
        // Another problem in the same storage, every variable free in both (a wide box): its
        // first step is a new one's, not the last problem's factor's.
        let wide = |q: &mut BoxQp<6>| {
            q.lo = [-100.0; 6];
            q.hi = [100.0; 6];
        };
        wide(&mut kept);
        kept.start();
        kept.iterate();
        assert_eq!(kept.factored, Some(6));
        let mut new = boxed(1.0);
        wide(&mut new);
        (kept.h, kept.g) = (new.h, new.g);
        kept.start();
        new.start();
        kept.iterate();
        new.iterate();
        assert_eq!(kept.z.map(f64::to_bits), new.z.map(f64::to_bits));
    }

    #[test]
    fn an_unconstrained_problem_takes_one_newton_step() {
        let mut q = BoxQp::<2> {
            h: [[3.0, 1.0], [1.0, 2.0]],
            g: [-1.0, 1.0],
            lo: [-100.0; 2],
            hi: [100.0; 2],
            ..Default::default()
        };
        q.start();
        q.iterate();
        // H z = -g: z = (3/5, -4/5).
        assert!(
            (q.z[0] - 0.6).abs() < 1e-12 && (q.z[1] + 0.8).abs() < 1e-12,
            "{:?}",
            q.z
        );
    }
}
