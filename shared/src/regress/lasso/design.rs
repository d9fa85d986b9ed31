//! The part of a fit that depends on a cell's points alone: the reusable
//! workspace, the centred basis columns and the [`CellDesign`] (means and
//! basis Gram) that every fit of the cell shares. Separate from the
//! response-dependent preparation, which reads what this builds.

use super::columns::{NC, P};
use super::dot::{dot, gram_lower, sum8};
use super::validate::{validate_points, FitError};
use crate::regress::basis::{N_CHI, PRODUCT_PAIRS as PAIRS};

/// Reusable buffers for [`prepare_cell`] / [`fit_cell_with`]: keep one per
/// thread so a fit allocates nothing once the buffers have grown to the cell
/// size.
///
/// [`prepare_cell`]: super::prepare_cell
/// [`fit_cell_with`]: super::fit_cell_with
#[derive(Debug, Default, Clone)]
pub struct LassoWorkspace {
    /// `n x NC` column-major: centred basis columns, then the centred response.
    pub(super) x: Vec<f64>,
    /// Raw chi transposed, `n x N_CHI` column-major.
    t: Vec<f64>,
    /// Residual scratch, length `n`.
    pub(super) r: Vec<f64>,
    /// Standardised feature columns, `n x N_FEATURES` column-major.
    pub(super) f: Vec<f64>,
    /// Whose centred basis columns `x` holds: (design id, its points'
    /// address, count). The fits of one cell share them (one per roll pair
    /// and action, run one after another), and building them was half of a
    /// fit's preparation.
    pub(super) cols: Option<(u64, usize, usize)>,
}

impl LassoWorkspace {
    pub fn new() -> Self {
        Self::default()
    }
}

/// The part of a cell's fit that depends on its points alone: the means
/// of the 35 basis columns and the Gram of the centred columns (630 of the
/// Gram's 666 entries). The coordinated job fits a response per (step,
/// roll pair, action) on the same points of a cell, so it computes this
/// once per cell ([`fit_cell_with_design`]) instead of once per fit: the
/// same bits, since every entry is the same arithmetic on the same inputs.
///
/// [`fit_cell_with_design`]: super::fit_cell_with_design
#[derive(Debug, Clone)]
pub struct CellDesign {
    /// Unique per design built (a clone shares it, and its points): what a
    /// workspace's cached basis columns are keyed by.
    pub(super) id: u64,
    pub(super) n: usize,
    pub(super) mean: [f64; P],
    /// Lower triangle, `[j * NC + i]` for `i >= j`, of the basis columns;
    /// the response's row is filled per fit.
    pub(super) gram: Box<[f64; NC * NC]>,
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
pub(super) fn cell_design_checked(ws: &mut LassoWorkspace, chi: &[[f64; N_CHI]]) -> CellDesign {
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
pub(super) fn basis_columns(
    ws: &mut LassoWorkspace,
    chi: &[[f64; N_CHI]],
    mean: Option<&[f64; P]>,
) -> [f64; P] {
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
