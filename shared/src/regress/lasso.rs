//! Per-cell regression of SPEC.md section 6 ("Basis", "Fit"): the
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

use crate::regress::basis::{N_BASIS, N_CHI, PRODUCT_PAIRS as PAIRS};

/// Unpenalised feature columns a fit may carry besides the basis (SPEC
/// 6.1's decoupled values: one per UAV). Stated here, where the columns
/// are projected out of the Gram, so the regression does not depend on
/// the layer that computes them.
pub const N_FEATURES: usize = 2;

/// Penalised (non-intercept) columns.
const P: usize = N_BASIS - 1;
/// Columns of the work matrix: the 35 basis columns and the response.
const NC: usize = N_BASIS;

/// A column is kept only if its variance not explained by the kept earlier
/// columns is at least this fraction of its variance (1 - R^2 >= 1e-9). Below
/// that the normal equations could not resolve it anyway (condition number
/// beyond 1e9 in `G`); the tolerance sits well above the ~1e-15 at which exact
/// duplicates land after rounding.
pub const SCREEN_TOL: f64 = 1e-9;

/// A column (or the response) whose population std is at most this fraction
/// of its mean's magnitude is constant: its centred values would be rounding
/// noise (a constant column centres to ~1e-14 of its value).
const CONST_TOL: f64 = 1e-9;

/// Relative tolerance of the KKT test that decides whether a column enters
/// the active set (on top of a rounding bound).
const KKT_TOL: f64 = 1e-11;

/// Per-fit diagnostics.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FitDiagnostics {
    /// `1 - RSS / TSS`; for a constant response (TSS = 0) it is 1 if the
    /// residual is zero too (always the case here) and 0 otherwise.
    pub r2: f64,
    /// Non-zero coefficients among the 35 non-intercept ones.
    pub nnz: usize,
    /// `sqrt(RSS / n)`.
    pub resid_sd: f64,
    /// Active-set steps (each one closed-form face solve); 0 for least squares
    /// and when the all-zero solution is optimal from the start.
    pub iterations: usize,
}

/// Fitted quadratic of one cell, coefficients in the raw basis
/// ([`crate::regress::basis`] order).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CellFit {
    pub coef: [f64; N_BASIS],
    /// Raw coefficients of the unpenalised feature columns (SPEC 6.1), when
    /// the fit had them: the fitted value adds `features[f] * F_f`.
    pub features: Option<[f64; N_FEATURES]>,
    pub diag: FitDiagnostics,
}

impl CellFit {
    /// The coefficients as a `Q_k` slot stores them: basis, then features.
    pub fn terms(&self) -> Vec<f64> {
        let mut t = self.coef.to_vec();
        t.extend(self.features.iter().flatten());
        t
    }
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum FitError {
    #[error("too few points: {n} (need more than {N_BASIS})")]
    TooFewPoints { n: usize },
    #[error("dimension mismatch in {what}: expected {expected}, got {got}")]
    DimensionMismatch {
        what: &'static str,
        expected: usize,
        got: usize,
    },
    #[error("non-finite response at row {row}")]
    NonFiniteResponse { row: usize },
    #[error("non-finite predictor column {column} at row {row}")]
    NonFinitePredictor { row: usize, column: usize },
    #[error("non-finite decoupled-value feature at row {row}")]
    NonFiniteFeature { row: usize },
    #[error("invalid penalty lambda = {0} (must be finite and >= 0)")]
    InvalidLambda(f64),
    #[error("basis products overflow: Gram matrix not finite")]
    Overflow,
    #[error("square-root lasso active-set method did not converge in {iterations} steps")]
    NotConverged { iterations: usize },
}

/// Reusable buffers for [`prepare_cell`] / [`fit_cell_with`]: keep one per
/// thread so a fit allocates nothing once the buffers have grown to the cell
/// size.
#[derive(Debug, Default, Clone)]
pub struct LassoWorkspace {
    /// `n x NC` column-major: centred basis columns, then the centred response.
    x: Vec<f64>,
    /// Raw chi transposed, `n x N_CHI` column-major.
    t: Vec<f64>,
    /// Residual scratch, length `n`.
    r: Vec<f64>,
    /// Standardised feature columns, `n x N_FEATURES` column-major.
    f: Vec<f64>,
    /// Whose centred basis columns `x` holds: (design id, its points'
    /// address, count). The fits of one cell share them (one per roll pair
    /// and action, run one after another), and building them was half of a
    /// fit's preparation.
    cols: Option<(u64, usize, usize)>,
}

impl LassoWorkspace {
    pub fn new() -> Self {
        Self::default()
    }
}

/// The kept columns, their standardised Gram matrix with its Cholesky
/// factor, and the least-squares solution. Compact indices `0..p`; `keep`
/// maps them to the penalised column index `0..P` (basis index minus one).
#[derive(Debug, Clone)]
struct Reduced {
    p: usize,
    keep: [usize; P],
    /// Row-major, stride `P`, both triangles.
    g: [f64; P * P],
    /// Lower Cholesky factor of `g`, row-major, stride `P`.
    l: [f64; P * P],
    b_ls: [f64; P],
}

impl Reduced {
    /// Screens the candidate columns in order (left-looking Cholesky that
    /// skips dependent columns) and solves least squares. `gfull(i, j)` and
    /// `c[i]` are indexed by penalised column `0..p_all`.
    fn new(p_all: usize, cand: &[bool], gfull: impl Fn(usize, usize) -> f64, c: &[f64]) -> Self {
        let mut red = Reduced {
            p: 0,
            keep: [0; P],
            g: [0.0; P * P],
            l: [0.0; P * P],
            b_ls: [0.0; P],
        };
        let mut m = 0;
        let mut v = [0.0; P];
        for (j, &is_cand) in cand.iter().enumerate().take(p_all) {
            let gjj = gfull(j, j);
            if !is_cand || gjj.is_nan() || gjj <= 0.0 {
                continue;
            }
            for (vk, &kk) in v.iter_mut().zip(&red.keep[..m]) {
                *vk = gfull(j, kk);
            }
            if chol_append(&mut red.l, m, &v[..m], gjj, SCREEN_TOL) {
                red.keep[m] = j;
                m += 1;
            }
        }
        red.p = m;
        for a in 0..m {
            for b in 0..m {
                red.g[a * P + b] = gfull(red.keep[a], red.keep[b]);
            }
            red.b_ls[a] = c[red.keep[a]];
        }
        chol_solve(&red.l, m, &mut red.b_ls);
        red
    }
}

/// Appends a column to the `m x m` factor `L` of `G_AA` (row-major, stride
/// `P`): `v = G_{A,j}`, `gjj = G_jj`. Refuses (false, `L` unchanged in its
/// leading block) when the new pivot, the part of `G_jj` not explained by
/// `A`, is below `tol * gjj`.
fn chol_append(l: &mut [f64; P * P], m: usize, v: &[f64], gjj: f64, tol: f64) -> bool {
    let (head, tail) = l.split_at_mut(m * P);
    let row = &mut tail[..P];
    for k in 0..m {
        let lk = &head[k * P..k * P + k + 1];
        row[k] = (v[k] - dot(&row[..k], &lk[..k])) / lk[k];
    }
    let d = gjj - dot(&row[..m], &row[..m]);
    if d.is_nan() || d <= tol * gjj {
        return false;
    }
    row[m] = d.sqrt();
    true
}

/// Removes row and column `r` of the `m x m` factor: drop row `r` of `L`, then
/// Givens rotations on column pairs `(k, k+1)` restore the triangle (right
/// multiplication by an orthogonal matrix keeps `L L^T`).
fn chol_delete(l: &mut [f64; P * P], m: usize, r: usize) {
    for i in r..m - 1 {
        let (dst, src) = l.split_at_mut((i + 1) * P);
        dst[i * P..i * P + i + 2].copy_from_slice(&src[..i + 2]);
    }
    for k in r..m - 1 {
        let a = l[k * P + k];
        let b = l[k * P + k + 1];
        let h = (a * a + b * b).sqrt();
        let (c, s) = (a / h, b / h);
        l[k * P + k] = h;
        l[k * P + k + 1] = 0.0;
        for i in k + 1..m - 1 {
            let x = l[i * P + k];
            let y = l[i * P + k + 1];
            l[i * P + k] = c * x + s * y;
            l[i * P + k + 1] = c * y - s * x;
        }
    }
}

/// Solves `L L^T x = x` in place for the leading `m x m` factor (both
/// sweeps walk rows of the row-major factor, so they vectorise).
fn chol_solve(l: &[f64; P * P], m: usize, x: &mut [f64]) {
    for i in 0..m {
        let row = &l[i * P..i * P + i + 1];
        x[i] = (x[i] - dot(&row[..i], &x[..i])) / row[i];
    }
    for i in (0..m).rev() {
        let row = &l[i * P..i * P + i + 1];
        let xi = x[i] / row[i];
        x[i] = xi;
        for (xk, &lik) in x[..i].iter_mut().zip(&row[..i]) {
            *xk -= lik * xi;
        }
    }
}

/// `out = G v` for the compact `p x p` Gram matrix.
fn symv(g: &[f64; P * P], p: usize, v: &[f64], out: &mut [f64]) {
    for i in 0..p {
        out[i] = dot(&g[i * P..i * P + p], &v[..p]);
    }
}

/// Dot product; eight fixed lanes so long (length-n) products vectorise and
/// are not latency-bound, with a fixed (deterministic) summation order.
#[inline(always)]
fn dot(a: &[f64], b: &[f64]) -> f64 {
    let n = a.len().min(b.len());
    let (a, b) = (&a[..n], &b[..n]);
    let mut acc = [0.0; 8];
    let ca = a.chunks_exact(8);
    let cb = b.chunks_exact(8);
    let tail: f64 = ca
        .remainder()
        .iter()
        .zip(cb.remainder())
        .map(|(x, y)| x * y)
        .sum();
    for (u, v) in ca.zip(cb) {
        for l in 0..8 {
            acc[l] += u[l] * v[l];
        }
    }
    acc.iter().sum::<f64>() + tail
}

/// Sum in eight lanes (see [`dot`]).
#[inline(always)]
fn sum8(a: &[f64]) -> f64 {
    let mut acc = [0.0; 8];
    let c = a.chunks_exact(8);
    let tail: f64 = c.remainder().iter().sum();
    for u in c {
        for l in 0..8 {
            acc[l] += u[l];
        }
    }
    acc.iter().sum::<f64>() + tail
}

/// Result of the Gram-form solver.
struct Solved {
    iterations: usize,
    rss: f64,
}

/// The active columns of the square-root lasso in Cholesky-factor order,
/// their signs, and the lower factor `l` of `G_AA`, kept current by appends
/// and Givens deletions (O(m^2) each).
struct ActiveSet {
    on: [bool; P],
    sign: [f64; P],
    idx: [usize; P],
    l: [f64; P * P],
    m: usize,
}

impl ActiveSet {
    /// Every column active with the sign of its least-squares coefficient
    /// (`b` holds them), whose factor is the reduced Gram's.
    fn least_squares(red: &Reduced, b: &[f64; P]) -> ActiveSet {
        let mut s = ActiveSet {
            on: [false; P],
            sign: [0.0; P],
            idx: [0; P],
            l: red.l,
            m: red.p,
        };
        for (j, &bj) in b[..red.p].iter().enumerate() {
            s.idx[j] = j;
            s.on[j] = true;
            s.sign[j] = bj.signum();
        }
        s
    }

    /// Drops, last to first, every active column `drop` picks (it sees
    /// the column index and may zero the column's coefficient); whether
    /// any was dropped.
    fn remove_where(&mut self, mut drop: impl FnMut(usize) -> bool) -> bool {
        let mut any = false;
        for r in (0..self.m).rev() {
            if drop(self.idx[r]) {
                self.on[self.idx[r]] = false;
                chol_delete(&mut self.l, self.m, r);
                self.idx.copy_within(r + 1..self.m, r);
                self.m -= 1;
                any = true;
            }
        }
        any
    }

    /// Appends column `j` with `sign`; `false` (nothing changed) when it is
    /// numerically dependent on the active columns.
    fn try_add(&mut self, g: &[f64; P * P], j: usize, sign: f64) -> bool {
        let mut v = [0.0; P];
        for r in 0..self.m {
            v[r] = g[self.idx[r] * P + j];
        }
        if !chol_append(&mut self.l, self.m, &v[..self.m], g[j * P + j], 0.0) {
            return false;
        }
        self.idx[self.m] = j;
        self.m += 1;
        self.on[j] = true;
        self.sign[j] = sign;
        true
    }
}

/// The square-root lasso restricted to the active face: `u_A = b_ls_A + e`
/// is least squares on A with `e = G_AA^-1 G_{A,notA} b_ls_notA`;
/// `w = lambda G_AA^-1 s_A`, `q = lambda s_A^T w`, and `r0` the residual
/// sum of squares of `u`.
struct Face {
    e: [f64; P],
    w: [f64; P],
    q: f64,
    r0: f64,
}

impl Face {
    fn of(red: &Reduced, rss_ls: f64, lambda: f64, set: &ActiveSet) -> Face {
        let (p, g, b_ls, m) = (red.p, &red.g, &red.b_ls, set.m);
        let (mut e, mut w, mut bn, mut d) = ([0.0; P], [0.0; P], [0.0; P], [0.0; P]);
        for j in 0..p {
            bn[j] = if set.on[j] { 0.0 } else { b_ls[j] };
        }
        for r in 0..m {
            e[r] = dot(&g[set.idx[r] * P..set.idx[r] * P + p], &bn[..p]);
            w[r] = lambda * set.sign[set.idx[r]];
        }
        chol_solve(&set.l, m, &mut e[..m]);
        chol_solve(&set.l, m, &mut w[..m]);
        let q: f64 = (0..m).map(|r| lambda * set.sign[set.idx[r]] * w[r]).sum();
        // R0_A = RSS_ls + d0^T G d0 with d0 = u - b_ls (u zero-padded); since
        // (G d0)_A = 0 by construction, d0^T G d0 = -sum_{j not in A} b_ls_j
        // (G d0)_j, which needs only the inactive rows.
        for j in 0..p {
            d[j] = -bn[j];
        }
        for r in 0..m {
            d[set.idx[r]] = e[r];
        }
        let mut dgd = 0.0;
        for j in 0..p {
            if !set.on[j] {
                dgd -= b_ls[j] * dot(&g[j * P..j * P + p], &d[..p]);
            }
        }
        Face {
            e,
            w,
            q,
            r0: (rss_ls + dgd).max(0.0),
        }
    }
}

/// The inactive, unblocked column that violates the KKT condition
/// `|H_j^T r| <= lambda ||r||` most (`H^T r = -G d`, `d = b - b_ls`; the
/// rounding bound on `(G d)_j` allows for exact fits where both sides are
/// at rounding level), with its `(G d)_j`.
fn kkt_violator(
    red: &Reduced,
    set: &ActiveSet,
    blocked: &[bool; P],
    b: &[f64; P],
    thr: f64,
) -> Option<(usize, f64)> {
    let p = red.p;
    let mut d = [0.0; P];
    for j in 0..p {
        d[j] = b[j] - red.b_ls[j];
    }
    let mut best = 0.0;
    let mut found = None;
    for (j, &blocked_j) in blocked[..p].iter().enumerate() {
        if set.on[j] || blocked_j {
            continue;
        }
        let row = &red.g[j * P..j * P + p];
        let gdj = dot(row, &d[..p]);
        let bound: f64 = row.iter().zip(&d[..p]).map(|(a, b)| (a * b).abs()).sum();
        let viol = gdj.abs() - thr * (1.0 + KKT_TOL) - 64.0 * f64::EPSILON * bound;
        if viol > best {
            best = viol;
            found = Some((j, gdj));
        }
    }
    found
}

/// Exact square-root lasso in Gram form (see the module docs). `b` receives
/// the compact standardised coefficients.
fn solve_sqrt_lasso(red: &Reduced, rss_ls: f64, lambda: f64, b: &mut [f64; P]) -> Result<Solved, FitError> {
    let p = red.p;
    let b_ls = &red.b_ls;
    *b = [0.0; P];
    b[..p].copy_from_slice(&b_ls[..p]);
    if lambda == 0.0 || p == 0 {
        return Ok(Solved {
            iterations: 0,
            rss: rss_ls,
        });
    }

    // All-zero solution: |H_j^T yc| <= lambda ||yc|| for every j, with
    // H^T yc = G b_ls and ||yc||^2 = RSS_ls + b_ls^T G b_ls (consistent with
    // the d-form used below).
    let mut gv = [0.0; P];
    symv(&red.g, p, b_ls, &mut gv);
    let yy = rss_ls + dot(&b_ls[..p], &gv[..p]);
    let thr0 = lambda * yy.max(0.0).sqrt();
    if gv[..p].iter().all(|v| v.abs() <= thr0) {
        *b = [0.0; P];
        return Ok(Solved {
            iterations: 0,
            rss: yy,
        });
    }

    // Start: least squares, every column active with its LS sign. LS
    // coefficients can only be exactly zero by accident; drop them.
    let mut set = ActiveSet::least_squares(red, b);
    set.remove_where(|i| b[i] == 0.0);
    // Columns just added whose first step immediately dropped them again (only
    // possible through rounding at a near-tie): skipped until b moves.
    let mut blocked = [false; P];
    let mut last_added = usize::MAX;
    let mut dir = [0.0; P];
    let max_iter = 50 * P;

    for iter in 0..max_iter {
        let Face { e, w, q, r0 } = Face::of(red, rss_ls, lambda, &set);
        let m = set.m;
        // Face minimiser (q < 1) or, when the face objective decreases without
        // bound (q >= 1: convex with negative asymptotic slope along -w, hence
        // decreasing everywhere), the unbounded ray along -w.
        let bounded = q < 1.0 - 1e-12;
        let sigma = if bounded {
            (r0 / (1.0 - q)).sqrt()
        } else {
            f64::INFINITY
        };
        for (r, dr) in dir[..m].iter_mut().enumerate() {
            let i = set.idx[r];
            *dr = if bounded {
                b_ls[i] + e[r] - sigma * w[r] - b[i]
            } else {
                -w[r]
            };
        }
        let tmax = if bounded { 1.0 } else { f64::INFINITY };
        let mut tc = tmax;
        let mut rc = usize::MAX;
        for (r, &dr) in dir[..m].iter().enumerate() {
            let i = set.idx[r];
            if set.sign[i] * dr < 0.0 {
                let t = (-b[i] / dr).max(0.0);
                if t < tc {
                    tc = t;
                    rc = r;
                }
            }
        }
        if rc != usize::MAX && tc < tmax {
            // Walk to the first zero crossing and drop that column (and any
            // that rounding pushed to or past zero with it).
            let moved = tc > 0.0;
            for (r, &dr) in dir[..m].iter().enumerate() {
                let i = set.idx[r];
                b[i] += tc * dr;
                if set.sign[i] * b[i] < 0.0 {
                    b[i] = 0.0;
                }
            }
            let dropped = set.idx[rc];
            b[dropped] = 0.0;
            set.remove_where(|i| b[i] == 0.0 && (i == dropped || i != last_added));
            if moved {
                blocked = [false; P];
            } else if dropped == last_added {
                blocked[dropped] = true;
            }
            last_added = usize::MAX;
            continue;
        }
        if !bounded {
            // Ray with no zero crossing: impossible for a coercive objective
            // except through rounding.
            return Err(FitError::NotConverged { iterations: iter });
        }
        // Reached the face minimiser.
        let mut moved = false;
        for r in 0..m {
            let i = set.idx[r];
            let t = b_ls[i] + e[r] - sigma * w[r];
            moved |= t != b[i];
            b[i] = t;
        }
        if moved {
            blocked = [false; P];
        }
        last_added = usize::MAX;
        let sign = set.sign;
        let dropped = set.remove_where(|i| {
            let out = sign[i] * b[i] <= 0.0;
            if out {
                b[i] = 0.0;
            }
            out
        });
        if dropped {
            continue;
        }
        let Some((j, gdj)) = kkt_violator(red, &set, &blocked, b, lambda * sigma) else {
            // At a face minimiser ||r||^2 = R0 + sigma^2 q = sigma^2.
            return Ok(Solved {
                iterations: iter + 1,
                rss: sigma * sigma,
            });
        };
        if set.try_add(&red.g, j, -gdj.signum()) {
            b[j] = 0.0;
            last_added = j;
        } else {
            // Numerically dependent on the active set: cannot enter.
            blocked[j] = true;
        }
    }
    Err(FitError::NotConverged { iterations: max_iter })
}

/// A cell after the O(n) work: everything [`PreparedCell::fit`] needs to
/// solve for any `lambda` in microseconds (so e.g. least squares and the
/// lasso can share one Gram build).
#[derive(Debug, Clone)]
pub struct PreparedCell {
    n: usize,
    /// Mean and population std of each penalised column (basis index - 1);
    /// std 0 marks a constant column.
    mean: [f64; P],
    scale: [f64; P],
    ybar: f64,
    tss: f64,
    rss_ls: f64,
    red: Reduced,
    feat: Option<Projected>,
}

/// The unpenalised feature columns of a fit, projected out in Gram form:
/// for fixed basis coefficients the optimal feature coefficients are their
/// least squares on the remaining residual, so the square-root lasso with
/// unpenalised `F` is exactly the square-root lasso on `P H, P y` with `P`
/// the projection off `F` (and the intercept). `P H` has the Gram `G - A
/// D^-1 A^T` (`A = H^T F`, `D = F^T F`): a rank-2 update of the basis Gram,
/// so the cell design is still shared by every fit of the cell.
#[derive(Debug, Clone)]
struct Projected {
    /// Kept features (non-constant, not collinear with each other).
    kept: [bool; N_FEATURES],
    mean: [f64; N_FEATURES],
    scale: [f64; N_FEATURES],
    /// `D^-1` of the standardised kept features (zero rows for dropped ones).
    dinv: [[f64; N_FEATURES]; N_FEATURES],
    /// `a[f][j]`: standardised feature `f` dotted with centred column `j`
    /// (basis columns `0..P`, the response at `NC - 1`).
    a: [[f64; NC]; N_FEATURES],
}

impl Projected {
    /// `D^-1 v`.
    fn solve(&self, v: &[f64; N_FEATURES]) -> [f64; N_FEATURES] {
        std::array::from_fn(|f| (0..N_FEATURES).map(|g| self.dinv[f][g] * v[g]).sum())
    }
}

impl PreparedCell {
    /// Number of points.
    pub fn n(&self) -> usize {
        self.n
    }

    /// Number of basis columns kept (non-constant, not redundant), <= 35.
    pub fn kept_columns(&self) -> usize {
        self.red.p
    }

    /// Solves the square-root lasso with penalty `lambda` (0: least squares).
    pub fn fit(&self, lambda: f64) -> Result<CellFit, FitError> {
        check_lambda(lambda)?;
        let mut b = [0.0; P];
        let solved = solve_sqrt_lasso(&self.red, self.rss_ls, lambda, &mut b)?;
        let mut coef = [0.0; N_BASIS];
        let mut intercept = self.ybar;
        let mut nnz = 0;
        for (&bk, &j) in b.iter().zip(&self.red.keep[..self.red.p]) {
            if bk != 0.0 {
                nnz += 1;
                let raw = bk / self.scale[j];
                coef[1 + j] = raw;
                intercept -= raw * self.mean[j];
            }
        }
        let features = self.feat.as_ref().map(|p| {
            // gamma = D^-1 (F^T y - F^T X beta), beta the raw basis slopes.
            let mut v = [0.0; N_FEATURES];
            for (f, vf) in v.iter_mut().enumerate() {
                *vf = p.a[f][NC - 1];
                for (j, &c) in coef[1..].iter().enumerate() {
                    *vf -= p.a[f][j] * c;
                }
            }
            let g = p.solve(&v);
            let mut raw = [0.0; N_FEATURES];
            for f in 0..N_FEATURES {
                if p.kept[f] {
                    raw[f] = g[f] / p.scale[f];
                    intercept -= raw[f] * p.mean[f];
                }
            }
            raw
        });
        coef[0] = intercept;
        let rss = solved.rss;
        let r2 = if self.tss > 0.0 {
            1.0 - rss / self.tss
        } else if rss == 0.0 {
            1.0
        } else {
            0.0
        };
        Ok(CellFit {
            coef,
            features,
            diag: FitDiagnostics {
                r2,
                nnz,
                resid_sd: (rss / self.n as f64).sqrt(),
                iterations: solved.iterations,
            },
        })
    }
}

/// Checks shapes and finiteness of the raw inputs.
fn validate(chi: &[[f64; N_CHI]], y: &[f64]) -> Result<(), FitError> {
    let n = chi.len();
    if y.len() != n {
        return Err(FitError::DimensionMismatch {
            what: "responses (one per predictor row)",
            expected: n,
            got: y.len(),
        });
    }
    validate_points(chi)?;
    validate_response(y)
}

/// A penalty the solver takes: finite and non-negative (checked before
/// the O(n) work, so a bad `lambda` fails fast).
fn check_lambda(lambda: f64) -> Result<(), FitError> {
    if lambda.is_finite() && lambda >= 0.0 {
        Ok(())
    } else {
        Err(FitError::InvalidLambda(lambda))
    }
}

/// Enough points for the basis, all finite (what a [`CellDesign`] needs).
fn validate_points(chi: &[[f64; N_CHI]]) -> Result<(), FitError> {
    let n = chi.len();
    if n <= N_BASIS {
        return Err(FitError::TooFewPoints { n });
    }
    for (row, c) in chi.iter().enumerate() {
        if let Some(column) = c.iter().position(|v| !v.is_finite()) {
            return Err(FitError::NonFinitePredictor { row, column });
        }
    }
    Ok(())
}

fn validate_response(y: &[f64]) -> Result<(), FitError> {
    if let Some(row) = y.iter().position(|v| !v.is_finite()) {
        return Err(FitError::NonFiniteResponse { row });
    }
    Ok(())
}

/// True if a column with this mean and population std is constant up to
/// rounding.
fn is_constant(mean: f64, sd: f64) -> bool {
    sd.is_nan() || sd <= CONST_TOL * mean.abs()
}

/// The O(n) part of a fit: basis columns, centring, Gram matrix, screening,
/// least squares and its residual.
pub fn prepare_cell(
    ws: &mut LassoWorkspace,
    chi: &[[f64; N_CHI]],
    y: &[f64],
) -> Result<PreparedCell, FitError> {
    dispatch_avx2!(prepare_cell_avx2(ws, chi, y), prepare_cell_portable(ws, chi, y))
}

/// [`prepare_cell`] compiled for AVX2: the 8-lane sums run 4 lanes an
/// instruction instead of 2. Each lane keeps its order and Rust never
/// fuses multiply-adds, so the bits are the portable build's (tested).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn prepare_cell_avx2(
    ws: &mut LassoWorkspace,
    chi: &[[f64; N_CHI]],
    y: &[f64],
) -> Result<PreparedCell, FitError> {
    prepare_cell_portable(ws, chi, y)
}

/// The lower triangle of `X^T X` (`mbuf[j * NC + i]`, `i >= j`) of the
/// `NC` columns of length `n` stored one after another in `x`, bit for bit
/// `dot(x_i, x_j)` of every pair: each of the 8 lanes sums its points in
/// the same order, and lanes and tail combine the same way. It works in
/// blocks of points so that a block of all 36 columns (36 KB) stays in L1,
/// where pair-by-pair dots streamed 666 pairs of 32 KB columns through the
/// cache (measured: the Gram was a third of a quick training run).
#[inline(always)]
fn gram_lower(x: &[f64], n: usize, ncols: usize, mbuf: &mut [f64; NC * NC]) {
    let ncols = ncols.min(NC);
    const BLOCK: usize = 128; // points, a multiple of 8
    const PAIRS_LOWER: usize = NC * (NC + 1) / 2;
    let n8 = n - n % 8;
    let mut acc = [[0.0f64; 8]; PAIRS_LOWER];
    let mut lo = 0;
    while lo < n8 {
        let hi = (lo + BLOCK).min(n8);
        // Pair (i, j) accumulates into acc[p], p counting i = j.. within j.
        let mut p = 0;
        for j in 0..ncols {
            let cj = &x[j * n + lo..j * n + hi];
            // Four pairs at a time: four independent chains of adds, so
            // the loop runs at the adder's throughput, not its latency.
            let mut i = j;
            while i + 4 <= ncols {
                let c0 = &x[i * n + lo..i * n + hi];
                let c1 = &x[(i + 1) * n + lo..(i + 1) * n + hi];
                let c2 = &x[(i + 2) * n + lo..(i + 2) * n + hi];
                let c3 = &x[(i + 3) * n + lo..(i + 3) * n + hi];
                let (mut a0, mut a1, mut a2, mut a3) = (acc[p], acc[p + 1], acc[p + 2], acc[p + 3]);
                let chunks = cj
                    .chunks_exact(8)
                    .zip(c0.chunks_exact(8))
                    .zip(c1.chunks_exact(8))
                    .zip(c2.chunks_exact(8))
                    .zip(c3.chunks_exact(8));
                for ((((v, u0), u1), u2), u3) in chunks {
                    for l in 0..8 {
                        a0[l] += u0[l] * v[l];
                        a1[l] += u1[l] * v[l];
                        a2[l] += u2[l] * v[l];
                        a3[l] += u3[l] * v[l];
                    }
                }
                (acc[p], acc[p + 1], acc[p + 2], acc[p + 3]) = (a0, a1, a2, a3);
                i += 4;
                p += 4;
            }
            while i < ncols {
                let ci = &x[i * n + lo..i * n + hi];
                let a = &mut acc[p];
                for (u, v) in ci.chunks_exact(8).zip(cj.chunks_exact(8)) {
                    for l in 0..8 {
                        a[l] += u[l] * v[l];
                    }
                }
                i += 1;
                p += 1;
            }
        }
        lo = hi;
    }
    let mut p = 0;
    for j in 0..ncols {
        for i in j..ncols {
            let tail: f64 = x[i * n + n8..(i + 1) * n]
                .iter()
                .zip(&x[j * n + n8..(j + 1) * n])
                .map(|(u, v)| u * v)
                .sum();
            mbuf[j * NC + i] = acc[p].iter().sum::<f64>() + tail;
            p += 1;
        }
    }
}

/// The part of a cell's fit that depends on its points alone: the means
/// of the 35 basis columns and the Gram of the centred columns (630 of the
/// Gram's 666 entries). The coordinated job fits a response per (step,
/// roll pair, action) on the same points of a cell, so it computes this
/// once per cell ([`fit_cell_with_design`]) instead of once per fit: the
/// same bits, since every entry is the same arithmetic on the same inputs.
#[derive(Debug, Clone)]
pub struct CellDesign {
    /// Unique per design built (a clone shares it, and its points): what a
    /// workspace's cached basis columns are keyed by.
    id: u64,
    n: usize,
    mean: [f64; P],
    /// Lower triangle, `[j * NC + i]` for `i >= j`, of the basis columns;
    /// the response's row is filled per fit.
    gram: Box<[f64; NC * NC]>,
}

impl CellDesign {
    /// The design of the points `chi` (more than 36, finite).
    pub fn new(ws: &mut LassoWorkspace, chi: &[[f64; N_CHI]]) -> Result<Self, FitError> {
        dispatch_avx2!(cell_design_avx2(ws, chi), cell_design_portable(ws, chi))
    }

    /// Points the design was computed from.
    pub fn len(&self) -> usize {
        self.n
    }

    pub fn is_empty(&self) -> bool {
        self.n == 0
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn cell_design_avx2(ws: &mut LassoWorkspace, chi: &[[f64; N_CHI]]) -> Result<CellDesign, FitError> {
    cell_design_portable(ws, chi)
}

#[inline(always)]
fn cell_design_portable(ws: &mut LassoWorkspace, chi: &[[f64; N_CHI]]) -> Result<CellDesign, FitError> {
    validate_points(chi)?;
    Ok(cell_design_checked(ws, chi))
}

/// [`CellDesign::new`] for points already validated.
#[inline(always)]
fn cell_design_checked(ws: &mut LassoWorkspace, chi: &[[f64; N_CHI]]) -> CellDesign {
    static NEXT_ID: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
    let n = chi.len();
    let mean = basis_columns(ws, chi, None);
    let mut gram = Box::new([0.0; NC * NC]);
    gram_lower(&ws.x[..n * NC], n, P, &mut gram);
    let id = NEXT_ID.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    CellDesign { id, n, mean, gram }
}

/// Transposes `chi` into `ws.t` and writes the 35 centred basis columns
/// into `ws.x` (0..7 chi, 7..35 products of raw chi), centred by `mean`
/// or, without it, by their own means (computed first: sums and dot
/// products of the raw chi columns). Returns the means used. Centring
/// before the Gram avoids its cancellation (raw products are ~1e4, their
/// means too).
#[inline(always)]
fn basis_columns(ws: &mut LassoWorkspace, chi: &[[f64; N_CHI]], mean: Option<&[f64; P]>) -> [f64; P] {
    let n = chi.len();
    let nf = n as f64;
    ws.cols = None;
    if ws.x.len() < n * NC {
        ws.x.resize(n * NC, 0.0);
    }
    if ws.r.len() < n {
        ws.r.resize(n, 0.0);
    }
    if ws.t.len() < n * N_CHI {
        ws.t.resize(n * N_CHI, 0.0);
    }
    let x = &mut ws.x[..n * NC];
    let t = &mut ws.t[..n * N_CHI];
    for (i, c) in chi.iter().enumerate() {
        for a in 0..N_CHI {
            t[a * n + i] = c[a];
        }
    }
    let mean = match mean {
        Some(m) => *m,
        None => {
            let mut m = [0.0; P];
            for a in 0..N_CHI {
                m[a] = sum8(&t[a * n..(a + 1) * n]) / nf;
            }
            for (k, &(a, b)) in PAIRS.iter().enumerate() {
                m[N_CHI + k] = dot(&t[a * n..(a + 1) * n], &t[b * n..(b + 1) * n]) / nf;
            }
            m
        }
    };
    for j in 0..P {
        let col = &mut x[j * n..(j + 1) * n];
        let mu = mean[j];
        if j < N_CHI {
            for (o, &u) in col.iter_mut().zip(&t[j * n..(j + 1) * n]) {
                *o = u - mu;
            }
        } else {
            let (a, b) = PAIRS[j - N_CHI];
            let ca = &t[a * n..(a + 1) * n];
            let cb = &t[b * n..(b + 1) * n];
            for ((o, &u), &v) in col.iter_mut().zip(ca).zip(cb) {
                *o = u * v - mu;
            }
        }
    }
    mean
}

#[inline(always)]
fn prepare_cell_portable(
    ws: &mut LassoWorkspace,
    chi: &[[f64; N_CHI]],
    y: &[f64],
) -> Result<PreparedCell, FitError> {
    validate(chi, y)?;
    let design = cell_design_checked(ws, chi);
    prepare_checked(ws, &design, y, None)
}

/// [`prepare_cell`] for points whose [`CellDesign`] is known. Only their
/// count is checked (the caller pairs a design with its own points, which
/// the design validated); the response is checked in full.
#[inline(always)]
fn prepare_with_design_portable(
    ws: &mut LassoWorkspace,
    design: &CellDesign,
    chi: &[[f64; N_CHI]],
    y: &[f64],
    feats: Option<&[[f64; N_FEATURES]]>,
) -> Result<PreparedCell, FitError> {
    if chi.len() != design.n {
        return Err(FitError::DimensionMismatch {
            what: "points (the cell design's)",
            expected: design.n,
            got: chi.len(),
        });
    }
    if y.len() != design.n {
        return Err(FitError::DimensionMismatch {
            what: "responses (one per predictor row)",
            expected: design.n,
            got: y.len(),
        });
    }
    validate_response(y)?;
    if let Some(f) = feats {
        if f.len() != design.n {
            return Err(FitError::DimensionMismatch {
                what: "feature rows (one per point)",
                expected: design.n,
                got: f.len(),
            });
        }
        if let Some(row) = f.iter().position(|r| r.iter().any(|v| !v.is_finite())) {
            return Err(FitError::NonFiniteFeature { row });
        }
    }
    // The columns depend on the points and the design's means alone, so a
    // workspace that holds this design's keeps them (same bits).
    let key = Some((design.id, chi.as_ptr() as usize, chi.len()));
    if ws.cols != key {
        basis_columns(ws, chi, Some(&design.mean));
        ws.cols = key;
    }
    prepare_checked(ws, design, y, feats)
}

/// The response-dependent part of a fit: `ws.x` holds the design's basis
/// columns (centred by its means) and `y` has been validated against it.
#[inline(always)]
fn prepare_checked(
    ws: &mut LassoWorkspace,
    design: &CellDesign,
    y: &[f64],
    feats: Option<&[[f64; N_FEATURES]]>,
) -> Result<PreparedCell, FitError> {
    let n = design.n;
    let nf = n as f64;
    let mut mean = [0.0; NC];
    mean[..P].copy_from_slice(&design.mean);
    mean[NC - 1] = sum8(y) / nf;
    let x = &mut ws.x[..n * NC];
    {
        let mu = mean[NC - 1];
        for (o, &u) in x[(NC - 1) * n..NC * n].iter_mut().zip(y) {
            *o = u - mu;
        }
    }
    // A constant response: exactly zero centred values, so every slope, the
    // RSS and the TSS are exactly 0.
    {
        let yc = &mut x[(NC - 1) * n..NC * n];
        if is_constant(mean[NC - 1], (dot(yc, yc) / nf).sqrt()) {
            yc.fill(0.0);
            mean[NC - 1] = y[0];
        }
    }

    // Gram of the centred columns (lower triangle), column-major 36x36,
    // by our own fixed-order dot products rather than a BLAS-style kernel:
    // those pick SIMD widths and blocking at run time, and a task must give
    // the same bits on every worker's CPU model. The basis block is the
    // design's; the response's row is the same 8-lane dots (bit for bit
    // what [`gram_lower`] gives, tested).
    let mut mbuf = *design.gram;
    {
        let yc = &x[(NC - 1) * n..NC * n];
        for j in 0..NC {
            mbuf[j * NC + NC - 1] = dot(yc, &x[j * n..(j + 1) * n]);
        }
    }
    // Before any projection: the scales and the TSS are the basis's own.
    let diag0: [f64; NC] = std::array::from_fn(|j| mbuf[j * NC + j]);
    let feat = feats.map(|f| project_features(&mut ws.f, x, n, f, &mut mbuf));
    let mg = |i: usize, j: usize| {
        if i >= j {
            mbuf[j * NC + i]
        } else {
            mbuf[i * NC + j]
        }
    };
    for j in 0..NC {
        for i in j..NC {
            if !mg(i, j).is_finite() {
                return Err(FitError::Overflow);
            }
        }
    }

    // Standardise: H_j = X_j / s_j with the population std s_j, so
    // G_ij = M_ij / (s_i s_j) and diag(G) = n.
    let mut scale = [0.0; P];
    let mut cand = [false; P];
    let mut c = [0.0; P];
    for j in 0..P {
        let sd = (diag0[j] / nf).sqrt();
        // A column the features explain (all but SCREEN_TOL of its
        // variance) is dropped like a redundant one.
        if sd > 0.0 && !is_constant(mean[j], sd) && mg(j, j) > SCREEN_TOL * diag0[j] {
            scale[j] = sd;
            cand[j] = true;
            c[j] = mg(NC - 1, j) / sd;
        }
    }
    let tss = diag0[NC - 1];
    let red = Reduced::new(P, &cand, |i, j| mg(i, j) / (scale[i] * scale[j]), &c);

    // The least-squares RSS from the data residual r = yc - H b_ls (one pass)
    // rather than as yy - c^T b_ls, which cancels catastrophically for good
    // fits. (One step of iterative refinement of b_ls was measured to change
    // fitted values by ~1e-15 relative: not worth a second pass.)
    let mut beta = [0.0; P];
    for k in 0..red.p {
        let j = red.keep[k];
        beta[j] = red.b_ls[k] / scale[j];
    }
    let r = &mut ws.r[..n];
    r.copy_from_slice(&x[(NC - 1) * n..NC * n]);
    // r -= H b, column by column (fixed order, as for the Gram matrix).
    for (j, &b) in beta.iter().enumerate() {
        for (ri, &xi) in r.iter_mut().zip(&x[j * n..(j + 1) * n]) {
            *ri -= xi * b;
        }
    }
    if let Some(p) = &feat {
        // r -= F gamma, gamma = D^-1 F^T r: the projected residual.
        let f = &ws.f[..N_FEATURES * n];
        let fr: [f64; N_FEATURES] = std::array::from_fn(|g| dot(&f[g * n..(g + 1) * n], r));
        let gamma = p.solve(&fr);
        for (g, &gm) in gamma.iter().enumerate() {
            for (ri, &fi) in r.iter_mut().zip(&f[g * n..(g + 1) * n]) {
                *ri -= fi * gm;
            }
        }
    }
    let rss_ls = dot(r, r);

    let mut mean_p = [0.0; P];
    mean_p.copy_from_slice(&mean[..P]);
    Ok(PreparedCell {
        n,
        mean: mean_p,
        scale,
        ybar: mean[NC - 1],
        tss,
        rss_ls,
        red,
        feat,
    })
}

/// Centres and standardises the feature columns into `ws.f`, drops a
/// constant one or one collinear with the first (same tolerances as the
/// basis screening), and projects them out of the lower-triangle Gram
/// `mbuf` of the centred basis columns and response (see [`Projected`]).
#[inline(always)]
fn project_features(
    fbuf: &mut Vec<f64>,
    x: &[f64],
    n: usize,
    feats: &[[f64; N_FEATURES]],
    mbuf: &mut [f64; NC * NC],
) -> Projected {
    let nf = n as f64;
    if fbuf.len() < N_FEATURES * n {
        fbuf.resize(N_FEATURES * n, 0.0);
    }
    let mut p = Projected {
        kept: [false; N_FEATURES],
        mean: [0.0; N_FEATURES],
        scale: [0.0; N_FEATURES],
        dinv: [[0.0; N_FEATURES]; N_FEATURES],
        a: [[0.0; NC]; N_FEATURES],
    };
    for g in 0..N_FEATURES {
        let col = &mut fbuf[g * n..(g + 1) * n];
        for (o, row) in col.iter_mut().zip(feats) {
            *o = row[g];
        }
        let mu = sum8(col) / nf;
        for o in col.iter_mut() {
            *o -= mu;
        }
        let sd = (dot(col, col) / nf).sqrt();
        p.mean[g] = mu;
        if sd > 0.0 && !is_constant(mu, sd) {
            p.scale[g] = sd;
            p.kept[g] = true;
            for o in col.iter_mut() {
                *o /= sd;
            }
        } else {
            col.fill(0.0);
        }
    }
    let f = &fbuf[..N_FEATURES * n];
    let fcol = |g: usize| &f[g * n..(g + 1) * n];
    // D of the standardised kept columns (diagonal n), inverted in closed
    // form; the second is dropped when the first explains it.
    let d01 = dot(fcol(0), fcol(1));
    match p.kept {
        [true, true] if nf * nf - d01 * d01 > SCREEN_TOL * nf * nf => {
            let det = nf * nf - d01 * d01;
            p.dinv = [[nf / det, -d01 / det], [-d01 / det, nf / det]];
        }
        [true, _] => {
            p.kept[1] = false;
            p.dinv[0][0] = 1.0 / nf;
        }
        [false, true] => p.dinv[1][1] = 1.0 / nf,
        [false, false] => {}
    }
    for g in 0..N_FEATURES {
        if p.kept[g] {
            for j in 0..NC {
                p.a[g][j] = dot(fcol(g), &x[j * n..(j + 1) * n]);
            }
        }
    }
    // mbuf -= A D^-1 A^T on the lower triangle (i >= j).
    for j in 0..NC {
        let dj = p.solve(&std::array::from_fn(|g| p.a[g][j]));
        for i in j..NC {
            let s: f64 = (0..N_FEATURES).map(|g| p.a[g][i] * dj[g]).sum();
            mbuf[j * NC + i] -= s;
        }
    }
    p
}

/// Fits one cell (see the module docs) with fresh buffers. For many fits use
/// [`fit_cell_with`] and one [`LassoWorkspace`] per thread.
pub fn fit_cell(chi: &[[f64; N_CHI]], y: &[f64], lambda: f64) -> Result<CellFit, FitError> {
    fit_cell_with(&mut LassoWorkspace::new(), chi, y, lambda)
}

/// [`fit_cell_with`] for points whose [`CellDesign`] is known: the same
/// bits, without recomputing the basis block of the Gram.
pub fn fit_cell_with_design(
    ws: &mut LassoWorkspace,
    design: &CellDesign,
    chi: &[[f64; N_CHI]],
    y: &[f64],
    lambda: f64,
) -> Result<CellFit, FitError> {
    check_lambda(lambda)?;
    prepare_cell_with_design(ws, design, chi, y, None)?.fit(lambda)
}

/// [`fit_cell_with_design`] with unpenalised feature columns (SPEC 6.1):
/// one row of `N_FEATURES` values per point. The fit's `features` holds
/// their raw coefficients; a constant or collinear feature gets 0.
pub fn fit_cell_with_features(
    ws: &mut LassoWorkspace,
    design: &CellDesign,
    chi: &[[f64; N_CHI]],
    y: &[f64],
    feats: &[[f64; N_FEATURES]],
    lambda: f64,
) -> Result<CellFit, FitError> {
    check_lambda(lambda)?;
    prepare_cell_with_design(ws, design, chi, y, Some(feats))?.fit(lambda)
}

/// [`prepare_cell`] for points whose [`CellDesign`] is known, optionally
/// with unpenalised feature columns.
pub fn prepare_cell_with_design(
    ws: &mut LassoWorkspace,
    design: &CellDesign,
    chi: &[[f64; N_CHI]],
    y: &[f64],
    feats: Option<&[[f64; N_FEATURES]]>,
) -> Result<PreparedCell, FitError> {
    dispatch_avx2!(
        prepare_with_design_avx2(ws, design, chi, y, feats),
        prepare_with_design_portable(ws, design, chi, y, feats)
    )
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn prepare_with_design_avx2(
    ws: &mut LassoWorkspace,
    design: &CellDesign,
    chi: &[[f64; N_CHI]],
    y: &[f64],
    feats: Option<&[[f64; N_FEATURES]]>,
) -> Result<PreparedCell, FitError> {
    prepare_with_design_portable(ws, design, chi, y, feats)
}

/// [`fit_cell`] with caller-owned buffers.
pub fn fit_cell_with(
    ws: &mut LassoWorkspace,
    chi: &[[f64; N_CHI]],
    y: &[f64],
    lambda: f64,
) -> Result<CellFit, FitError> {
    check_lambda(lambda)?;
    prepare_cell(ws, chi, y)?.fit(lambda)
}

/// Square-root lasso on an already standardised problem in Gram form:
/// `g` = `H^T H` (`p x p`, row-major, `p <= 35`), `c` = `H^T y`, `yy` = `y^T y`
/// (`y`, `H` centred; no intercept). Same screening and solver as
/// [`fit_cell`], but the least-squares RSS is `yy - c^T b_ls` (no data to
/// refine against), so accuracy degrades when RSS << yy.
pub fn sqrt_lasso_gram(g: &[f64], c: &[f64], yy: f64, lambda: f64) -> Result<GramFit, FitError> {
    let p = c.len();
    if p > P {
        return Err(FitError::DimensionMismatch {
            what: "Gram columns (at most 35)",
            expected: P,
            got: p,
        });
    }
    if g.len() != p * p {
        return Err(FitError::DimensionMismatch {
            what: "Gram entries (p * p)",
            expected: p * p,
            got: g.len(),
        });
    }
    check_lambda(lambda)?;
    if !g.iter().chain(c).all(|v| v.is_finite()) || !yy.is_finite() {
        return Err(FitError::Overflow);
    }
    let cand = [true; P];
    let red = Reduced::new(p, &cand[..p], |i, j| g[i * p + j], c);
    let mut cb = 0.0;
    for k in 0..red.p {
        cb += c[red.keep[k]] * red.b_ls[k];
    }
    let rss_ls = (yy - cb).max(0.0);
    let mut b = [0.0; P];
    let solved = solve_sqrt_lasso(&red, rss_ls, lambda, &mut b)?;
    let mut out = vec![0.0; p];
    for k in 0..red.p {
        out[red.keep[k]] = b[k];
    }
    Ok(GramFit {
        b: out,
        sigma: solved.rss.sqrt(),
        rss: solved.rss,
        iterations: solved.iterations,
    })
}

/// Solution of [`sqrt_lasso_gram`].
#[derive(Debug, Clone, PartialEq)]
pub struct GramFit {
    /// Coefficients of the columns of `H`.
    pub b: Vec<f64>,
    /// `||y - H b||`.
    pub sigma: f64,
    pub rss: f64,
    pub iterations: usize,
}

/// Largest violation of the square-root lasso KKT conditions by `fit`,
/// computed from the raw data (independently of the solver): with
/// `r = y - fitted`, standardised columns `H_j` (population std; constant
/// columns, which the fit must leave at 0, skipped) and `rho_j = H_j^T r /
/// ||r||`:
/// - intercept: `|sum r| / ||r||`,
/// - `b_j != 0`: `|rho_j - lambda sign(b_j)|`,
/// - `b_j == 0`: `max(0, |rho_j| - lambda)`,
///
/// all divided by `max(lambda, 1)`. Returns 0 when `r == 0` (a perfect fit,
/// where these ratios are undefined) and infinity for invalid shapes.
/// O(n) memory and O(36 n) time: for tests and audits.
pub fn kkt_violation(chi: &[[f64; N_CHI]], y: &[f64], lambda: f64, fit: &CellFit) -> f64 {
    let n = chi.len();
    if n == 0 || y.len() != n {
        return f64::INFINITY;
    }
    let r: Vec<f64> = chi
        .iter()
        .zip(y)
        .map(|(c, &yi)| yi - crate::regress::basis::eval_quadratic(&fit.coef, c))
        .collect();
    let rn = r.iter().map(|v| v * v).sum::<f64>().sqrt();
    if rn == 0.0 {
        return 0.0;
    }
    let mut worst = r.iter().sum::<f64>().abs() / rn;
    let mut col = vec![0.0; n];
    for j in 0..P {
        for (o, c) in col.iter_mut().zip(chi) {
            *o = crate::regress::basis::quadratic_basis(c)[1 + j];
        }
        let mu = col.iter().sum::<f64>() / n as f64;
        let var = col.iter().map(|v| (v - mu) * (v - mu)).sum::<f64>() / n as f64;
        let sd = var.sqrt();
        if sd == 0.0 || is_constant(mu, sd) {
            continue;
        }
        let rho = col.iter().zip(&r).map(|(v, ri)| (v - mu) * ri).sum::<f64>() / (sd * rn);
        let bj = fit.coef[1 + j];
        let v = if bj != 0.0 {
            (rho - lambda * bj.signum()).abs()
        } else {
            (rho.abs() - lambda).max(0.0)
        };
        worst = worst.max(v);
    }
    worst / lambda.max(1.0)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::num::rng::{Purpose, Stream};
    use crate::regress::basis::{eval_quadratic, quadratic_basis, N_BASIS};
    use faer::prelude::SolveLstsq;
    use faer::Mat;
    use std::f64::consts::PI;

    /// Coordinate ranges of one mesh-like cell: UAV 1 in the first quadrant
    /// with relative heading in a quarter turn, UAV 2 in the second, `v` in
    /// the lower half. Narrow ranges make `chi_a` and `chi_a^2` strongly
    /// correlated, as in the real partition.
    const CELL: [(f64, f64); N_CHI] = [
        (0.0, 175.0),
        (0.0, 175.0),
        (-PI, -PI / 2.0),
        (-175.0, 0.0),
        (0.0, 175.0),
        (PI / 2.0, PI),
        (4.5, 8.5),
    ];
    /// Whole-mesh ranges.
    const WIDE: [(f64, f64); N_CHI] = [
        (-175.0, 175.0),
        (-175.0, 175.0),
        (-PI, PI),
        (-175.0, 175.0),
        (-175.0, 175.0),
        (-PI, PI),
        (4.5, 12.5),
    ];

    /// The blocked Gram is the pair-by-pair dot products bit for bit, for
    /// sizes below, at and around the block and lane widths.
    #[test]
    fn blocked_gram_is_pairwise_dots_bit_for_bit() {
        let mut rng = Stream::new(7, Purpose::Test, &[]);
        for n in [1usize, 7, 8, 9, 127, 128, 129, 1000, 4003] {
            let x: Vec<f64> = (0..n * NC).map(|_| rng.uniform_in(-50.0, 50.0)).collect();
            let mut m = [0.0; NC * NC];
            gram_lower(&x, n, NC, &mut m);
            for j in 0..NC {
                for i in j..NC {
                    let d = dot(&x[i * n..(i + 1) * n], &x[j * n..(j + 1) * n]);
                    assert_eq!(m[j * NC + i].to_bits(), d.to_bits(), "n {n} pair ({i}, {j})");
                }
            }
        }
    }

    /// Features that are smooth but not quadratic in the cell (what
    /// `Q_unc` looks like), and the fitted value with them.
    fn feature_rows(chi: &[[f64; N_CHI]]) -> Vec<[f64; N_FEATURES]> {
        chi.iter()
            .map(|c| [50.0 * (c[0] / 40.0).sin() + c[1], (c[3] / 60.0).powi(3) * 20.0])
            .collect()
    }

    fn fitted_with(fit: &CellFit, chi: &[[f64; N_CHI]], f: &[[f64; N_FEATURES]]) -> Vec<f64> {
        let g = fit.features.unwrap_or([0.0; N_FEATURES]);
        chi.iter()
            .zip(f)
            .map(|(c, r)| eval_quadratic(&fit.coef, c) + g[0] * r[0] + g[1] * r[1])
            .collect()
    }

    /// Least squares with unpenalised features (projected out in Gram form)
    /// is least squares on the 38 columns: QR of the raw design agrees to
    /// rounding (1e-9 relative, far below the 1e-2 noise), and the features'
    /// true coefficients are recovered within a few standard errors.
    #[test]
    fn features_least_squares_is_least_squares_on_all_columns() {
        let mut rng = Stream::new(21, Purpose::Test, &[]);
        let chi = draw_chi(&mut rng, 1500, &CELL);
        let f = feature_rows(&chi);
        let truth = random_truth(&mut rng, &CELL);
        let y: Vec<f64> = responses(&mut rng, &chi, &truth, 0.01)
            .iter()
            .zip(&f)
            .map(|(v, r)| v + 1.5 * r[0] - 0.7 * r[1])
            .collect();
        let mut ws = LassoWorkspace::new();
        let design = CellDesign::new(&mut ws, &chi).unwrap();
        let fit = fit_cell_with_features(&mut ws, &design, &chi, &y, &f, 0.0).unwrap();
        // Reference: QR on [basis, F] (columns equilibrated).
        let n = chi.len();
        let mut a = Mat::<f64>::zeros(n, N_BASIS + N_FEATURES);
        for (i, c) in chi.iter().enumerate() {
            for (k, v) in quadratic_basis(c).into_iter().chain(f[i]).enumerate() {
                a[(i, k)] = v;
            }
        }
        for k in 0..N_BASIS + N_FEATURES {
            let m = (0..n).map(|i| a[(i, k)].abs()).fold(0.0, f64::max);
            for i in 0..n {
                a[(i, k)] /= m;
            }
        }
        let rhs = Mat::<f64>::from_fn(n, 1, |i, _| y[i]);
        let x = a.qr().solve_lstsq(&rhs);
        let reference: Vec<f64> = (0..n).map(|i| (&a * &x)[(i, 0)]).collect();
        let ours = fitted_with(&fit, &chi, &f);
        assert!(
            rel_diff(&ours, &reference) < 1e-9,
            "{}",
            rel_diff(&ours, &reference)
        );
        let g = fit.features.unwrap();
        // Noise sd is 1% of the quadratic signal (order 10): the features'
        // coefficient errors are well under 0.05 at n = 1500.
        assert!((g[0] - 1.5).abs() < 0.05 && (g[1] + 0.7).abs() < 0.05, "{g:?}");
    }

    /// With a penalty, the basis part satisfies the square-root lasso KKT
    /// conditions for the response less the features' part, and the
    /// residual is orthogonal to each feature (their coefficients are
    /// unpenalised): the exact optimum, not an approximation.
    #[test]
    fn features_lasso_is_optimal_with_unpenalised_features() {
        let mut rng = Stream::new(22, Purpose::Test, &[]);
        let chi = draw_chi(&mut rng, 1200, &CELL);
        let f = feature_rows(&chi);
        let truth = random_truth(&mut rng, &CELL);
        let y: Vec<f64> = responses(&mut rng, &chi, &truth, 0.3)
            .iter()
            .zip(&f)
            .map(|(v, r)| v + 0.8 * r[0] + 0.4 * r[1])
            .collect();
        let mut ws = LassoWorkspace::new();
        let design = CellDesign::new(&mut ws, &chi).unwrap();
        for lambda in [1.0, 3.0, 10.0] {
            let fit = fit_cell_with_features(&mut ws, &design, &chi, &y, &f, lambda).unwrap();
            let g = fit.features.unwrap();
            let y_less: Vec<f64> = y
                .iter()
                .zip(&f)
                .map(|(v, r)| v - g[0] * r[0] - g[1] * r[1])
                .collect();
            let v = kkt_violation(&chi, &y_less, lambda, &fit);
            assert!(v < 1e-7, "lambda {lambda}: KKT violation {v}");
            let r: Vec<f64> = y
                .iter()
                .zip(fitted_with(&fit, &chi, &f))
                .map(|(a, b)| a - b)
                .collect();
            let rn = r.iter().map(|x| x * x).sum::<f64>().sqrt();
            for k in 0..N_FEATURES {
                let mu = f.iter().map(|x| x[k]).sum::<f64>() / f.len() as f64;
                let col: Vec<f64> = f.iter().map(|x| x[k] - mu).collect();
                let cn = col.iter().map(|x| x * x).sum::<f64>().sqrt();
                let rho = col.iter().zip(&r).map(|(a, b)| a * b).sum::<f64>() / (cn * rn);
                assert!(
                    rho.abs() < 1e-8,
                    "lambda {lambda} feature {k}: correlation with the residual {rho}"
                );
            }
        }
    }

    /// A constant feature (a cell the baseline's grid sees as one value)
    /// gets coefficient 0 and leaves the fit the plain fit; a feature equal
    /// to a basis column takes that column's place; non-finite features
    /// and a wrong row count are refused by name.
    #[test]
    fn degenerate_features_are_dropped_or_refused() {
        let mut rng = Stream::new(23, Purpose::Test, &[]);
        let chi = draw_chi(&mut rng, 900, &CELL);
        let truth = random_truth(&mut rng, &CELL);
        let y = responses(&mut rng, &chi, &truth, 0.1);
        let mut ws = LassoWorkspace::new();
        let design = CellDesign::new(&mut ws, &chi).unwrap();
        let plain = fit_cell_with_design(&mut ws, &design, &chi, &y, 0.0).unwrap();
        let constant: Vec<[f64; N_FEATURES]> = chi.iter().map(|_| [7.0, 7.0]).collect();
        let fit = fit_cell_with_features(&mut ws, &design, &chi, &y, &constant, 0.0).unwrap();
        assert_eq!(fit.features, Some([0.0, 0.0]));
        assert!(rel_diff(&fitted(&fit, &chi), &fitted(&plain, &chi)) < 1e-12);
        let dup: Vec<[f64; N_FEATURES]> = chi.iter().map(|c| [c[0], c[0] * 2.0]).collect();
        let fit = fit_cell_with_features(&mut ws, &design, &chi, &y, &dup, 0.0).unwrap();
        let d = fitted_with(&fit, &chi, &dup);
        assert!(
            rel_diff(&d, &fitted(&plain, &chi)) < 1e-9,
            "{}",
            rel_diff(&d, &fitted(&plain, &chi))
        );
        let mut bad = constant.clone();
        bad[5][1] = f64::NAN;
        assert_eq!(
            fit_cell_with_features(&mut ws, &design, &chi, &y, &bad, 0.0).unwrap_err(),
            FitError::NonFiniteFeature { row: 5 }
        );
        assert!(matches!(
            fit_cell_with_features(&mut ws, &design, &chi, &y, &constant[..10], 0.0),
            Err(FitError::DimensionMismatch { .. })
        ));
    }

    /// A fit from a precomputed design is the plain fit, bit for bit, and
    /// a design of other points is refused.
    #[test]
    fn fit_with_design_equals_plain_fit() {
        let mut rng = Stream::new(9, Purpose::Test, &[]);
        let chi = draw_chi(&mut rng, 777, &CELL);
        let mut ws = LassoWorkspace::new();
        let design = CellDesign::new(&mut ws, &chi).unwrap();
        for lambda in [0.0, 3.0] {
            for trial in 0..3 {
                let y: Vec<f64> = chi
                    .iter()
                    .map(|c| c[0] * c[4] * trial as f64 + c[2] + rng.uniform_in(-5.0, 5.0))
                    .collect();
                let a = fit_cell(&chi, &y, lambda).unwrap();
                let b = fit_cell_with_design(&mut ws, &design, &chi, &y, lambda).unwrap();
                for (u, v) in a.coef.iter().zip(&b.coef) {
                    assert_eq!(u.to_bits(), v.to_bits(), "lambda {lambda} trial {trial}");
                }
                assert_eq!(a.diag.r2.to_bits(), b.diag.r2.to_bits());
            }
        }
        let other = draw_chi(&mut rng, 500, &CELL);
        let y = vec![1.0; 500];
        assert!(matches!(
            fit_cell_with_design(&mut ws, &design, &other, &y, 0.0),
            Err(FitError::DimensionMismatch { .. })
        ));
    }

    /// A workspace shared by the fits of several cells, as a thread's is,
    /// gives each fit the bits of a fresh workspace: the cached basis
    /// columns are its design's, and any other use of the workspace drops
    /// them.
    #[test]
    fn shared_workspace_fits_are_fresh_workspace_fits() {
        let mut rng = Stream::new(10, Purpose::Test, &[]);
        let mut ws = LassoWorkspace::new();
        let cells: Vec<Vec<[f64; N_CHI]>> = (0..3).map(|_| draw_chi(&mut rng, 400, &CELL)).collect();
        let designs: Vec<CellDesign> = cells
            .iter()
            .map(|c| CellDesign::new(&mut ws, c).unwrap())
            .collect();
        for order in [[0, 0, 1, 0, 2, 2, 1], [2, 1, 0, 1, 1, 2, 0]] {
            for (step, &c) in order.iter().enumerate() {
                let y: Vec<f64> = cells[c]
                    .iter()
                    .map(|p| p[1] * p[5] + step as f64 + rng.uniform_in(-3.0, 3.0))
                    .collect();
                let fresh = fit_cell_with_design(&mut LassoWorkspace::new(), &designs[c], &cells[c], &y, 1.0)
                    .unwrap();
                let shared = fit_cell_with_design(&mut ws, &designs[c], &cells[c], &y, 1.0).unwrap();
                for (u, v) in fresh.coef.iter().zip(&shared.coef) {
                    assert_eq!(u.to_bits(), v.to_bits(), "order {order:?} step {step}");
                }
                if step == 3 {
                    // A plain fit and a new design in between rebuild the columns.
                    fit_cell(&cells[(c + 1) % 3], &y, 0.0).unwrap();
                    prepare_cell(&mut ws, &cells[(c + 1) % 3], &y).unwrap();
                    CellDesign::new(&mut ws, &cells[(c + 2) % 3]).unwrap();
                }
            }
        }
    }

    /// The AVX2 build of a cell's preparation gives the portable bits.
    #[test]
    fn dispatched_and_portable_preparation_agree() {
        let mut rng = Stream::new(8, Purpose::Test, &[]);
        let chi = draw_chi(&mut rng, 1001, &CELL);
        let y: Vec<f64> = chi
            .iter()
            .map(|c| c[0] * c[1] + rng.uniform_in(-10.0, 10.0))
            .collect();
        let a = prepare_cell(&mut LassoWorkspace::new(), &chi, &y).unwrap();
        let b = prepare_cell_portable(&mut LassoWorkspace::new(), &chi, &y).unwrap();
        let fa = a.fit(0.5).unwrap();
        let fb = b.fit(0.5).unwrap();
        assert_eq!(a.rss_ls.to_bits(), b.rss_ls.to_bits());
        for (u, v) in fa.coef.iter().zip(&fb.coef) {
            assert_eq!(u.to_bits(), v.to_bits());
        }
    }

    fn draw_chi(rng: &mut Stream, n: usize, ranges: &[(f64, f64); N_CHI]) -> Vec<[f64; N_CHI]> {
        (0..n)
            .map(|_| {
                let mut c = [0.0; N_CHI];
                for (v, &(lo, hi)) in c.iter_mut().zip(ranges) {
                    *v = rng.uniform_in(lo, hi);
                }
                c
            })
            .collect()
    }

    /// Random quadratic truth: each term has a typical contribution of order
    /// one over the ranges (so no term is negligible by scale alone), about
    /// half of them zero.
    fn random_truth(rng: &mut Stream, ranges: &[(f64, f64); N_CHI]) -> [f64; N_BASIS] {
        let mag: Vec<f64> = ranges.iter().map(|&(lo, hi)| lo.abs().max(hi.abs())).collect();
        let mut coef = [0.0; N_BASIS];
        coef[0] = rng.normal() * 10.0;
        for a in 0..N_CHI {
            if rng.uniform() < 0.5 {
                coef[1 + a] = rng.normal() / mag[a];
            }
        }
        for (k, &(a, b)) in PAIRS.iter().enumerate() {
            if rng.uniform() < 0.5 {
                coef[8 + k] = rng.normal() / (mag[a] * mag[b]);
            }
        }
        coef
    }

    /// Responses: truth plus Gaussian noise of `noise` times the signal's sd.
    fn responses(rng: &mut Stream, chi: &[[f64; N_CHI]], truth: &[f64; N_BASIS], noise: f64) -> Vec<f64> {
        let f: Vec<f64> = chi.iter().map(|c| eval_quadratic(truth, c)).collect();
        let n = f.len() as f64;
        let mu = f.iter().sum::<f64>() / n;
        let sd = (f.iter().map(|v| (v - mu) * (v - mu)).sum::<f64>() / n).sqrt();
        f.iter().map(|v| v + noise * sd * rng.normal()).collect()
    }

    fn fitted(fit: &CellFit, chi: &[[f64; N_CHI]]) -> Vec<f64> {
        chi.iter().map(|c| eval_quadratic(&fit.coef, c)).collect()
    }

    /// `||a - b|| / ||b||`.
    fn rel_diff(a: &[f64], b: &[f64]) -> f64 {
        let num: f64 = a.iter().zip(b).map(|(x, y)| (x - y) * (x - y)).sum();
        let den: f64 = b.iter().map(|y| y * y).sum();
        (num / den).sqrt()
    }

    /// Independent least squares: Householder QR (faer) on the raw basis with
    /// columns equilibrated by their max-abs (which leaves the fitted values
    /// unchanged and keeps QR's accuracy independent of the raw scales).
    /// `cols` selects the basis columns used.
    fn qr_fitted(chi: &[[f64; N_CHI]], y: &[f64], cols: &[usize]) -> Vec<f64> {
        let n = chi.len();
        let mut a = Mat::<f64>::zeros(n, cols.len());
        for (i, c) in chi.iter().enumerate() {
            let phi = quadratic_basis(c);
            for (k, &j) in cols.iter().enumerate() {
                a[(i, k)] = phi[j];
            }
        }
        for k in 0..cols.len() {
            let m = (0..n).map(|i| a[(i, k)].abs()).fold(0.0, f64::max);
            for i in 0..n {
                a[(i, k)] /= m;
            }
        }
        let mut rhs = Mat::<f64>::zeros(n, 1);
        for i in 0..n {
            rhs[(i, 0)] = y[i];
        }
        let x = a.qr().solve_lstsq(&rhs);
        let f = &a * &x;
        (0..n).map(|i| f[(i, 0)]).collect()
    }

    /// Closed form for `H^T H = n I` (derivation): the lasso with penalty
    /// `t = lambda sigma` soft-thresholds the least-squares coefficients
    /// `z_j = c_j / n` at `t / n`, and its RSS is
    /// `RSS_ls + n sum_j min(|z_j|, t/n)^2`. The square-root lasso is the
    /// fixed point `sigma^2 = RSS(lambda sigma)`. With the active set
    /// `A = {j : |z_j| > lambda sigma / n}` of size `k`, this is linear in
    /// `sigma^2`: `sigma^2 (1 - k lambda^2 / n) = RSS_ls + n sum_{j not in A}
    /// z_j^2`. Try `A` = the `k` largest `|z_j|` for `k = 0, 1, ...` and keep
    /// the one whose threshold `lambda sigma / n` separates them from the
    /// rest.
    fn orthogonal_closed_form(z: &[f64], rss_ls: f64, n: f64, lambda: f64) -> (Vec<f64>, f64) {
        let mut order: Vec<usize> = (0..z.len()).collect();
        order.sort_by(|&i, &j| z[j].abs().total_cmp(&z[i].abs()));
        for k in 0..=z.len() {
            let rest: f64 = order[k..].iter().map(|&j| z[j] * z[j]).sum();
            let denom = 1.0 - k as f64 * lambda * lambda / n;
            if denom <= 0.0 {
                break;
            }
            let sigma = ((rss_ls + n * rest) / denom).sqrt();
            let thr = lambda * sigma / n;
            let above = order[..k].iter().all(|&j| z[j].abs() > thr);
            let below = order[k..].iter().all(|&j| z[j].abs() <= thr);
            if above && below {
                let b = z.iter().map(|&v| v.signum() * (v.abs() - thr).max(0.0)).collect();
                return (b, sigma);
            }
        }
        panic!("no consistent active set");
    }

    #[test]
    fn orthogonal_design_matches_closed_form() {
        let n = 1000.0;
        let p = 10;
        let mut g = vec![0.0; p * p];
        for j in 0..p {
            g[j * p + j] = n;
        }
        let cases: [(&[f64], f64, f64); 4] = [
            (
                &[2.0, -1.0, 0.5, -0.2, 0.09, 0.05, -0.01, 0.0, 0.3, -0.12],
                n,
                3.0,
            ),
            (
                &[2.0, -1.0, 0.5, -0.2, 0.09, 0.05, -0.01, 0.0, 0.3, -0.12],
                n,
                0.5,
            ),
            (
                &[2.0, -1.0, 0.5, -0.2, 0.09, 0.05, -0.01, 0.0, 0.3, -0.12],
                0.01 * n,
                30.0,
            ),
            (&[0.01, -0.02, 0.005, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.001], n, 3.0),
        ];
        for (z, rss_ls, lambda) in cases {
            let c: Vec<f64> = z.iter().map(|v| v * n).collect();
            let yy = rss_ls + n * z.iter().map(|v| v * v).sum::<f64>();
            let (b_ref, sigma_ref) = orthogonal_closed_form(z, rss_ls, n, lambda);
            let fit = sqrt_lasso_gram(&g, &c, yy, lambda).unwrap();
            assert_eq!(fit.b.len(), p);
            for (j, (&bj, &rj)) in fit.b.iter().zip(&b_ref).enumerate() {
                assert!(
                    (bj - rj).abs() <= 1e-10 * (1.0 + rj.abs()),
                    "lambda {lambda} j {j}: {bj} vs {rj}"
                );
                assert_eq!(bj == 0.0, rj == 0.0, "support differs at {j}");
            }
            assert!((fit.sigma - sigma_ref).abs() <= 1e-10 * sigma_ref);
        }
        // The last case is all-zero: every |z_j| is below the threshold.
        let (b, _) = orthogonal_closed_form(&[0.01, -0.02, 0.005], n, n, 3.0);
        assert!(b.iter().all(|&v| v == 0.0));
    }

    #[test]
    fn lambda_zero_is_least_squares() {
        let all: Vec<usize> = (0..N_BASIS).collect();
        for seed in 0..3u64 {
            for &n in &[100usize, 1000, 10_000] {
                for ranges in [&CELL, &WIDE] {
                    let mut rng = Stream::new(seed, Purpose::Test, &[2, n as u64]);
                    let chi = draw_chi(&mut rng, n, ranges);
                    let truth = random_truth(&mut rng, ranges);
                    let y = responses(&mut rng, &chi, &truth, 0.5);
                    let fit = fit_cell(&chi, &y, 0.0).unwrap();
                    let f = fitted(&fit, &chi);
                    let f_qr = qr_fitted(&chi, &y, &all);
                    let d = rel_diff(&f, &f_qr);
                    assert!(d < 1e-8, "seed {seed} n {n}: rel diff {d}");
                    assert_eq!(fit.diag.nnz, 35);
                    assert_eq!(fit.diag.iterations, 0);
                }
            }
        }
    }

    #[test]
    fn kkt_holds_on_random_designs() {
        let mut partial = 0;
        for seed in 0..3u64 {
            for &n in &[100usize, 1000, 10_000] {
                for &lambda in &[0.5, 3.0, 30.0] {
                    for (ri, ranges) in [&CELL, &WIDE].into_iter().enumerate() {
                        let mut rng = Stream::new(seed, Purpose::Test, &[3, n as u64, ri as u64]);
                        let chi = draw_chi(&mut rng, n, ranges);
                        let truth = random_truth(&mut rng, ranges);
                        let noise = [0.05, 0.5, 3.0][(seed as usize + ri) % 3];
                        let y = responses(&mut rng, &chi, &truth, noise);
                        let fit = fit_cell(&chi, &y, lambda).unwrap();
                        let v = kkt_violation(&chi, &y, lambda, &fit);
                        assert!(
                            v < 1e-8,
                            "seed {seed} n {n} lambda {lambda} ranges {ri}: KKT violation {v} ({:?})",
                            fit.diag
                        );
                        if fit.diag.nnz > 0 && fit.diag.nnz < 35 {
                            partial += 1;
                        }
                        // Diagnostics are consistent with the data.
                        let f = fitted(&fit, &chi);
                        let rss: f64 = f.iter().zip(&y).map(|(a, b)| (a - b) * (a - b)).sum();
                        let sd = (rss / n as f64).sqrt();
                        assert!((fit.diag.resid_sd - sd).abs() <= 1e-8 * sd);
                        let nnz = fit.coef[1..].iter().filter(|&&c| c != 0.0).count();
                        assert_eq!(nnz, fit.diag.nnz);
                    }
                }
            }
        }
        // The designs must exercise the active-set logic, not just end at
        // least squares or at zero.
        assert!(partial >= 20, "only {partial} fits with a partial support");
    }

    #[test]
    fn kkt_violation_detects_wrong_fits() {
        let mut rng = Stream::new(7, Purpose::Test, &[4]);
        let chi = draw_chi(&mut rng, 2000, &CELL);
        let truth = random_truth(&mut rng, &CELL);
        let y = responses(&mut rng, &chi, &truth, 0.5);
        let fit = fit_cell(&chi, &y, 3.0).unwrap();
        let ls = fit_cell(&chi, &y, 0.0).unwrap();
        assert!(kkt_violation(&chi, &y, 3.0, &fit) < 1e-8);
        // The least-squares fit is not the lasso solution and vice versa.
        assert!(kkt_violation(&chi, &y, 3.0, &ls) > 1e-3);
        assert!(kkt_violation(&chi, &y, 0.0, &fit) > 1e-3);
        let mut off = fit;
        off.coef[0] += 1e-3;
        assert!(kkt_violation(&chi, &y, 3.0, &off) > 1e-6);
    }

    #[test]
    fn affine_invariances() {
        for (seed, &lambda) in [0.0, 0.5, 3.0, 30.0].iter().enumerate() {
            let mut rng = Stream::new(seed as u64, Purpose::Test, &[5]);
            let n = 2000;
            let chi = draw_chi(&mut rng, n, &CELL);
            let truth = random_truth(&mut rng, &CELL);
            let y = responses(&mut rng, &chi, &truth, 0.5);
            let fit = fit_cell(&chi, &y, lambda).unwrap();
            let f = fitted(&fit, &chi);

            // (a) Scaling chi_j by a != 0 scales each basis column by a
            // constant, which standardisation removes (a sign flip of a
            // standardised column just flips its coefficient): same fit for
            // every lambda.
            for (j, a) in [(0, -3.7), (2, 0.01), (6, 1e3)] {
                let chi2: Vec<_> = chi
                    .iter()
                    .map(|c| {
                        let mut c = *c;
                        c[j] *= a;
                        c
                    })
                    .collect();
                let fit2 = fit_cell(&chi2, &y, lambda).unwrap();
                let d = rel_diff(&fitted(&fit2, &chi2), &f);
                assert!(d < 1e-8, "lambda {lambda} scale chi[{j}] by {a}: {d}");
                assert_eq!(fit2.diag.nnz, fit.diag.nnz);
            }

            // (b) Shifting chi_j keeps the span of the basis (chi_j chi_k gains
            // b chi_k), so least squares is unchanged; the penalised fit is
            // not, since the standardised product columns change.
            let chi3: Vec<_> = chi
                .iter()
                .map(|c| {
                    let mut c = *c;
                    c[1] += 40.0;
                    c
                })
                .collect();
            let fit3 = fit_cell(&chi3, &y, lambda).unwrap();
            let d = rel_diff(&fitted(&fit3, &chi3), &f);
            if lambda == 0.0 {
                assert!(d < 1e-8, "shift, least squares: {d}");
            } else if fit.diag.nnz > 0 {
                // (At lambda = 30 here both fits are the all-zero solution.)
                assert!(d > 1e-9, "shift changed nothing at lambda {lambda}: {d}");
            }

            // (c) The square-root lasso is equivariant in y: y -> a y + c maps
            // the fit to a f + c for every lambda (the penalty is relative to
            // the residual norm), and the support is unchanged.
            let (ay, cy) = (-250.0, 1e4);
            let y4: Vec<f64> = y.iter().map(|v| ay * v + cy).collect();
            let fit4 = fit_cell(&chi, &y4, lambda).unwrap();
            let f_expected: Vec<f64> = f.iter().map(|v| ay * v + cy).collect();
            let d = rel_diff(&fitted(&fit4, &chi), &f_expected);
            assert!(d < 1e-8, "y equivariance at lambda {lambda}: {d}");
            assert_eq!(fit4.diag.nnz, fit.diag.nnz);
        }
    }

    #[test]
    fn sparse_truth_is_recovered() {
        // y = 3 + 2 chi0 - 1.5 chi1 chi2 + N(0, 0.01^2) over the whole-mesh
        // ranges, n = 10,000, lambda = 3.
        let n = 10_000;
        let sigma = 0.01;
        let mut rng = Stream::new(1, Purpose::Test, &[6]);
        let chi = draw_chi(&mut rng, n, &WIDE);
        let y: Vec<f64> = chi
            .iter()
            .map(|c| 3.0 + 2.0 * c[0] - 1.5 * c[1] * c[2] + sigma * rng.normal())
            .collect();
        let fit = fit_cell(&chi, &y, 3.0).unwrap();
        let i_lin = 1;
        let i_prod = crate::regress::basis::product_index(1, 2);

        // Standardised coefficient of column j is raw_j * sd_j. Least squares
        // would estimate each with standard error sigma sqrt(VIF_j) / sqrt(n)
        // (VIF_j = [Corr^-1]_jj of the standardised design); the square-root
        // lasso shrinks towards zero by about lambda sigma / sqrt(n) (a
        // 3-standard-error threshold in an orthogonal design), so a spurious
        // term's standardised coefficient exceeds 5 sigma sqrt(VIF_j) /
        // sqrt(n) only if its LS estimate is a >5-sigma outlier (probability
        // ~ 1e-5 over 33 terms). True terms are off by at most shrinkage plus
        // noise, the same bound.
        let (sd, vif) = standardised_stats(&chi);
        for j in 0..P {
            let bound = 5.0 * sigma * vif[j].sqrt() / (n as f64).sqrt();
            let b_std = fit.coef[1 + j] * sd[j];
            let truth = match 1 + j {
                k if k == i_lin => 2.0,
                k if k == i_prod => -1.5,
                _ => 0.0,
            } * sd[j];
            assert!(
                (b_std - truth).abs() <= bound,
                "basis {}: standardised {b_std} vs {truth} (bound {bound})",
                1 + j
            );
        }
        assert!(fit.coef[i_lin] != 0.0 && fit.coef[i_prod] != 0.0);
        assert!((fit.coef[0] - 3.0).abs() < 1e-2, "intercept {}", fit.coef[0]);
        assert!(fit.diag.r2 > 1.0 - 1e-9);
        assert!((fit.diag.resid_sd - sigma).abs() < 0.05 * sigma);
        // Sparse: most spurious terms are exactly zero.
        assert!(fit.diag.nnz <= 12, "nnz {}", fit.diag.nnz);
        assert!(kkt_violation(&chi, &y, 3.0, &fit) < 1e-8);
    }

    /// Population sd of each non-intercept basis column and its variance
    /// inflation factor, computed independently (faer QR of the standardised
    /// design: VIF_j = n [(H^T H)^-1]_jj = n ||row j of R^-1||^2).
    fn standardised_stats(chi: &[[f64; N_CHI]]) -> (Vec<f64>, Vec<f64>) {
        let n = chi.len();
        let mut h = Mat::<f64>::zeros(n, P);
        for (i, c) in chi.iter().enumerate() {
            let phi = quadratic_basis(c);
            for j in 0..P {
                h[(i, j)] = phi[1 + j];
            }
        }
        let mut sd = vec![0.0; P];
        for j in 0..P {
            let mu = (0..n).map(|i| h[(i, j)]).sum::<f64>() / n as f64;
            let var = (0..n).map(|i| (h[(i, j)] - mu).powi(2)).sum::<f64>() / n as f64;
            sd[j] = var.sqrt();
            for i in 0..n {
                h[(i, j)] = (h[(i, j)] - mu) / sd[j];
            }
        }
        // (H^T H)^-1 diagonal via least squares against the identity rows:
        // solve H X = E_j is not what we want; use the normal matrix instead.
        let gram = h.transpose() * &h;
        let inv = gram.qr().solve_lstsq(&Mat::<f64>::identity(P, P));
        let vif = (0..P).map(|j| n as f64 * inv[(j, j)]).collect();
        (sd, vif)
    }

    #[test]
    fn bad_input_is_rejected() {
        let mut rng = Stream::new(3, Purpose::Test, &[7]);
        let chi = draw_chi(&mut rng, 200, &CELL);
        let y: Vec<f64> = chi.iter().map(|c| c[0] + c[6]).collect();
        assert_eq!(
            fit_cell(&chi[..36], &y[..36], 3.0),
            Err(FitError::TooFewPoints { n: 36 })
        );
        assert!(fit_cell(&chi[..37], &y[..37], 3.0).is_ok());
        assert!(matches!(
            fit_cell(&chi, &y[..199], 3.0),
            Err(FitError::DimensionMismatch { .. })
        ));
        let mut y_nan = y.clone();
        y_nan[17] = f64::NAN;
        assert_eq!(
            fit_cell(&chi, &y_nan, 3.0),
            Err(FitError::NonFiniteResponse { row: 17 })
        );
        let mut chi_inf = chi.clone();
        chi_inf[42][4] = f64::INFINITY;
        assert_eq!(
            fit_cell(&chi_inf, &y, 3.0),
            Err(FitError::NonFinitePredictor { row: 42, column: 4 })
        );
        for lambda in [-1.0, f64::NAN, f64::INFINITY] {
            assert!(matches!(
                fit_cell(&chi, &y, lambda),
                Err(FitError::InvalidLambda(_))
            ));
        }
        let big: Vec<_> = chi.iter().map(|c| c.map(|v| v * 1e160)).collect();
        assert_eq!(fit_cell(&big, &y, 3.0), Err(FitError::Overflow));
    }

    #[test]
    fn constant_predictor_is_handled() {
        // v constant: v and v^2 are constant, every v chi_k duplicates chi_k.
        // All of them get coefficient 0, and the fit equals the one on the
        // remaining 28 columns.
        let mut rng = Stream::new(4, Purpose::Test, &[8]);
        let n = 3000;
        let mut chi = draw_chi(&mut rng, n, &CELL);
        for c in chi.iter_mut() {
            c[6] = 7.3;
        }
        let truth = random_truth(&mut rng, &CELL);
        let y = responses(&mut rng, &chi, &truth, 0.5);
        let uses_v = |k: usize| {
            k == 7 || crate::regress::basis::product_pair(k).is_some_and(|(a, b)| a == 6 || b == 6)
        };
        let cols: Vec<usize> = (0..N_BASIS).filter(|&k| !uses_v(k)).collect();
        assert_eq!(cols.len(), 28);
        let prepared = prepare_cell(&mut LassoWorkspace::new(), &chi, &y).unwrap();
        assert_eq!(prepared.kept_columns(), 27);
        for lambda in [0.0, 3.0, 30.0] {
            let fit = prepared.fit(lambda).unwrap();
            for k in 1..N_BASIS {
                if uses_v(k) {
                    assert_eq!(fit.coef[k], 0.0, "basis {k}");
                }
            }
            assert!(kkt_violation(&chi, &y, lambda, &fit) < 1e-8);
            if lambda == 0.0 {
                let d = rel_diff(&fitted(&fit, &chi), &qr_fitted(&chi, &y, &cols));
                assert!(d < 1e-8, "{d}");
            }
        }
        // Constant response: slopes 0, intercept the constant, r2 = 1.
        let yc = vec![0.1; n];
        let fit = fit_cell(&chi, &yc, 3.0).unwrap();
        assert_eq!(fit.diag.nnz, 0);
        assert_eq!(fit.coef[0], 0.1);
        assert_eq!(fit.diag.r2, 1.0);
        assert_eq!(fit.diag.resid_sd, 0.0);
    }

    /// Square-root lasso objective of a raw-basis fit:
    /// `||y - fitted|| + lambda sum_j |raw_j| sd_j` (standardised l1 norm).
    fn objective(chi: &[[f64; N_CHI]], y: &[f64], sd: &[f64], lambda: f64, coef: &[f64; N_BASIS]) -> f64 {
        let rss: f64 = chi
            .iter()
            .zip(y)
            .map(|(c, yi)| (yi - eval_quadratic(coef, c)).powi(2))
            .sum();
        rss.sqrt() + lambda * (0..P).map(|j| coef[1 + j].abs() * sd[j]).sum::<f64>()
    }

    #[test]
    fn exact_quadratic_data() {
        // Noise-free data. On the whole-mesh design with n = 10,000 the
        // interpolant is the square-root lasso solution at lambda = 3
        // (q = lambda^2 s^T G^-1 s < 1 on its sign pattern). On a narrow cell
        // with n = 500, q > 1 and a sparser fit with a non-zero residual has a
        // lower objective: the fit must then beat the interpolant and satisfy
        // the KKT conditions.
        for (ranges, n, interpolates) in [(&WIDE, 10_000, true), (&CELL, 500, false)] {
            let mut rng = Stream::new(5, Purpose::Test, &[9, n as u64]);
            let chi = draw_chi(&mut rng, n, ranges);
            let truth = random_truth(&mut rng, ranges);
            let y: Vec<f64> = chi.iter().map(|c| eval_quadratic(&truth, c)).collect();
            let ls = fit_cell(&chi, &y, 0.0).unwrap();
            assert!(rel_diff(&fitted(&ls, &chi), &y) < 1e-9);
            let fit = fit_cell(&chi, &y, 3.0).unwrap();
            let d = rel_diff(&fitted(&fit, &chi), &y);
            if interpolates {
                assert!(d < 1e-9, "{d}");
            } else {
                assert!(d > 1e-6, "{d}");
                assert!(kkt_violation(&chi, &y, 3.0, &fit) < 1e-8);
                let (sd, _) = standardised_stats(&chi);
                let o_fit = objective(&chi, &y, &sd, 3.0, &fit.coef);
                let o_ls = objective(&chi, &y, &sd, 3.0, &ls.coef);
                assert!(o_fit < o_ls, "{o_fit} vs interpolant {o_ls}");
            }
        }
    }

    #[test]
    fn no_perturbation_improves_the_objective() {
        // Direct optimality check, independent of the KKT algebra.
        let mut rng = Stream::new(8, Purpose::Test, &[11]);
        let n = 1000;
        let chi = draw_chi(&mut rng, n, &CELL);
        let truth = random_truth(&mut rng, &CELL);
        let y = responses(&mut rng, &chi, &truth, 1.0);
        let (sd, _) = standardised_stats(&chi);
        for lambda in [0.5, 3.0, 30.0] {
            let fit = fit_cell(&chi, &y, lambda).unwrap();
            let o = objective(&chi, &y, &sd, lambda, &fit.coef);
            for _ in 0..200 {
                let mut c = fit.coef;
                // A random step of 1e-5 in standardised units on a few
                // coordinates, intercept re-centred.
                for _ in 0..3 {
                    let j = rng.below(P);
                    c[1 + j] += 1e-5 * rng.normal() / sd[j];
                }
                c[0] += 1e-5 * rng.normal();
                let o2 = objective(&chi, &y, &sd, lambda, &c);
                assert!(o2 >= o - 1e-12 * o, "lambda {lambda}: {o2} < {o}");
            }
        }
    }

    #[test]
    fn prepared_cell_reuse_and_determinism() {
        let mut rng = Stream::new(6, Purpose::Test, &[10]);
        let chi = draw_chi(&mut rng, 1500, &WIDE);
        let truth = random_truth(&mut rng, &WIDE);
        let y = responses(&mut rng, &chi, &truth, 1.0);
        let mut ws = LassoWorkspace::new();
        // A bigger cell first, so the workspace is reused with stale content.
        let chi_big = draw_chi(&mut rng, 4000, &CELL);
        let y_big = responses(&mut rng, &chi_big, &truth, 1.0);
        fit_cell_with(&mut ws, &chi_big, &y_big, 3.0).unwrap();
        let prepared = prepare_cell(&mut ws, &chi, &y).unwrap();
        assert_eq!(prepared.n(), 1500);
        for lambda in [0.0, 3.0] {
            let a = prepared.fit(lambda).unwrap();
            let b = fit_cell(&chi, &y, lambda).unwrap();
            assert_eq!(a, b, "lambda {lambda}: bitwise equal");
        }
    }
}
