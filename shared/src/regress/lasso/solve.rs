//! The exact square-root lasso in Gram form: the screened, reduced problem
//! and the primal active-set method described in the module docs of
//! `regress::lasso`, plus its public entry for an already standardised Gram.
//! It sees only Gram entries, never points: the O(n) work is elsewhere.

use super::chol::{chol_append, chol_delete, chol_solve, symv};
use super::columns::{P, SCREEN_TOL};
use super::dot::dot;
use super::validate::{check_lambda, FitError};

/// Relative tolerance of the KKT test that decides whether a column enters
/// the active set (on top of a rounding bound).
const KKT_TOL: f64 = 1e-11;

/// The kept columns, their standardised Gram matrix with its Cholesky
/// factor, and the least-squares solution. Compact indices `0..p`; `keep`
/// maps them to the penalised column index `0..P` (basis index minus one).
#[derive(Debug, Clone)]
pub(super) struct Reduced {
    pub(super) p: usize,
    pub(super) keep: [usize; P],
    /// Row-major, stride `P`, both triangles.
    g: [f64; P * P],
    /// Lower Cholesky factor of `g`, row-major, stride `P`.
    l: [f64; P * P],
    pub(super) b_ls: [f64; P],
}

impl Reduced {
    /// Screens the candidate columns in order (left-looking Cholesky that
    /// skips dependent columns) and solves least squares. `gfull(i, j)` and
    /// `c[i]` are indexed by penalised column `0..p_all`.
    pub(super) fn new(p_all: usize, cand: &[bool], gfull: impl Fn(usize, usize) -> f64, c: &[f64]) -> Self {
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

/// Result of the Gram-form solver.
pub(super) struct Solved {
    pub(super) iterations: usize,
    pub(super) rss: f64,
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
pub(super) fn solve_sqrt_lasso(
    red: &Reduced,
    rss_ls: f64,
    lambda: f64,
    b: &mut [f64; P],
) -> Result<Solved, FitError> {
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

/// Square-root lasso on an already standardised problem in Gram form:
/// `g` = `H^T H` (`p x p`, row-major, `p <= 35`), `c` = `H^T y`, `yy` = `y^T y`
/// (`y`, `H` centred; no intercept). Same screening and solver as
/// [`fit_cell`], but the least-squares RSS is `yy - c^T b_ls` (no data to
/// refine against), so accuracy degrades when RSS << yy.
///
/// [`fit_cell`]: super::fit_cell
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
