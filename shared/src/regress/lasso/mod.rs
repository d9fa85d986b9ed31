//! Per-cell regression of docs/model.md section 6 ("Basis", "Fit"): the
//! square-root lasso
//!
//! ```text
//!     minimise_{b0, b}  || y - b0 - H b ||_2 + lambda || b ||_1
//! ```
//!
//! on the 35 non-intercept columns of the quadratic basis
//! ([`crate::regress::basis`]), standardised within the cell (zero mean, unit
//! *population* standard deviation, i.e. divided by `n`, so every standardised
//! column has squared norm exactly `n`), with the intercept unpenalised and
//! the coefficients returned in the RAW basis: `eval_quadratic(&fit.coef,
//! chi)` is the fitted value. `lambda == 0` is plain least squares.
//!
//! # Method
//!
//! 1. The `n x 36` matrix of centred basis columns and centred response is
//!    built in one write pass (means first, from the raw chi columns, so the
//!    Gram has no cancellation: raw products are ~1e4 and so are their
//!    means); fixed-order dot products form its 36x36 Gram matrix (lower
//!    triangle).
//!    That is the O(n) part and nearly all of the cost. Standardising is a
//!    rescaling of the Gram entries afterwards.
//! 2. Constant columns (population std <= 1e-9 of |mean|) are dropped, and
//!    so are columns that are linear combinations of earlier ones (left-looking
//!    Cholesky: a column whose residual variance given the kept earlier ones is
//!    below [`SCREEN_TOL`] of its variance). Dropped columns get coefficient 0.
//!    This is what makes a constant `v` work: `v` and `v^2` are constant and
//!    every `v chi_k` duplicates `chi_k`; for such exact duplicates dropping
//!    one copy leaves the optimum unchanged.
//! 3. Least squares `b_ls` from the Cholesky factor, and its RSS from the
//!    data residual (one more pass) rather than as `yy - c^T b`, a difference
//!    that cancels catastrophically for good fits.
//! 4. The square-root lasso is solved *exactly* in Gram form by a primal
//!    active-set method (Osborne-Presnell-Turlach style, adapted to the
//!    un-squared norm). On an active set `A` with signs `s`, stationarity
//!    `G_AA b_A = c_A - lambda ||r|| s` and `||r||^2 = R0_A + sigma^2 q` with
//!    `q = lambda^2 s^T G_AA^-1 s` give the face minimiser in closed form:
//!    `sigma^2 = R0_A / (1 - q)`, `b_A = u_A - sigma lambda G_AA^-1 s`
//!    (`u_A`, `R0_A`: least squares on `A`). From a sign-feasible point the
//!    method walks towards that minimiser, stopping at the first coefficient
//!    that reaches zero (dropped); at a face minimiser it adds the inactive
//!    column that violates `|H_j^T r| <= lambda ||r||` most. The objective
//!    decreases strictly, so it terminates, at a point that satisfies the KKT
//!    conditions to rounding. Everything is expressed through `d = b - b_ls`,
//!    with `||r||^2 = RSS_ls + d^T G d` and `H^T r = -G d`, which keeps full
//!    relative accuracy however small the residual is.
//!
//! This replaces the scaled-lasso fixed point with coordinate descent that
//! the first design suggested: the two have the same solution (the scaled
//! lasso's fixed point `sigma = ||r(b(sigma))||` is exactly the closed form
//! above), but coordinate descent on the strongly correlated columns of a
//! quadratic basis (`x` and `x^2` in a cell) converges at a rate set by the
//! condition number and cannot reach 1e-14 in a bounded number of sweeps.
//! The active-set method is finite; it starts from least squares (all
//! columns active), so a mild lambda needs few steps, and each step is
//! O(35^2) (Cholesky factor updated by appends and Givens deletions).
//!
//! Degenerate cases, no special code: noise-free data (`RSS_ls = 0`) gives
//! the interpolant when that is the solution (`q < 1` on its sign pattern,
//! e.g. lambda = 3, n = 10,000 on whole-mesh ranges) and otherwise the
//! sparser fit with a non-zero residual that beats it; a constant response
//! gives all-zero slopes and `r2 = 1`; the all-zero solution is detected up
//! front (`max_j |H_j^T y| <= lambda ||y||`).
//!
//! Determinism: no parallelism, fixed summation orders, and no run-time
//! CPU dispatch on the fitting path (the Gram matrix and residuals use our
//! own eight-lane dot products; Rust never contracts to FMA), so a fit has
//! the same bits on every x86-64 CPU model. faer remains in the
//! independent checks (QR least squares) of the tests.

mod chol;
mod columns;
mod design;
mod dot;
mod features;
mod fit;
mod solve;
mod validate;

pub use columns::{N_FEATURES, SCREEN_TOL};
pub use design::{CellDesign, LassoWorkspace};
pub use fit::{
    fit_cell, fit_cell_with, fit_cell_with_design, fit_cell_with_features, kkt_violation, prepare_cell,
    prepare_cell_with_design, CellFit, FitDiagnostics, PreparedCell,
};
pub use solve::{sqrt_lasso_gram, GramFit};
pub use validate::FitError;

#[cfg(test)]
mod tests;
