//! The unpenalised feature columns (SPEC 6.1's decoupled values),
//! standardised and projected out of the Gram: a rank-2 update on top of
//! the shared cell design, kept apart from the basis work it modifies.

use super::columns::{is_constant, NC, N_FEATURES, SCREEN_TOL};
use super::dot::{dot, sum8};

/// The unpenalised feature columns of a fit, projected out in Gram form:
/// for fixed basis coefficients the optimal feature coefficients are their
/// least squares on the remaining residual, so the square-root lasso with
/// unpenalised `F` is exactly the square-root lasso on `P H, P y` with `P`
/// the projection off `F` (and the intercept). `P H` has the Gram `G - A
/// D^-1 A^T` (`A = H^T F`, `D = F^T F`): a rank-2 update of the basis Gram,
/// so the cell design is still shared by every fit of the cell.
#[derive(Debug, Clone)]
pub(super) struct Projected {
    /// Kept features (non-constant, not collinear with each other).
    pub(super) kept: [bool; N_FEATURES],
    pub(super) mean: [f64; N_FEATURES],
    pub(super) scale: [f64; N_FEATURES],
    /// `D^-1` of the standardised kept features (zero rows for dropped ones).
    dinv: [[f64; N_FEATURES]; N_FEATURES],
    /// `a[f][j]`: standardised feature `f` dotted with centred column `j`
    /// (basis columns `0..P`, the response at `NC - 1`).
    pub(super) a: [[f64; NC]; N_FEATURES],
}

impl Projected {
    /// `D^-1 v`.
    pub(super) fn solve(&self, v: &[f64; N_FEATURES]) -> [f64; N_FEATURES] {
        std::array::from_fn(|f| (0..N_FEATURES).map(|g| self.dinv[f][g] * v[g]).sum())
    }
}

/// Centres and standardises the feature columns into `ws.f`, drops a
/// constant one or one collinear with the first (same tolerances as the
/// basis screening), and projects them out of the lower-triangle Gram
/// `mbuf` of the centred basis columns and response (see [`Projected`]).
#[inline(always)]
pub(super) fn project_features(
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
