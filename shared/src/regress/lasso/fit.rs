//! From a cell's points and a response to a fit: the response-dependent
//! preparation (the O(n) pass, AVX2 and portable builds), the public
//! `fit_cell*` entries, the fitted result with its diagnostics, and the
//! independent KKT audit. The top of the lasso's files: it drives the
//! design, the feature projection and the solver.

use super::columns::{is_constant, NC, N_FEATURES, P, SCREEN_TOL};
use super::design::{basis_columns, cell_design_checked, CellDesign, LassoWorkspace};
use super::dot::{dot, sum8};
use super::features::{project_features, Projected};
use super::solve::{solve_sqrt_lasso, Reduced};
use super::validate::{check_lambda, validate, validate_response, FitError};
use crate::regress::basis::{N_BASIS, N_CHI};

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
    pub(super) rss_ls: f64,
    red: Reduced,
    feat: Option<Projected>,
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

#[inline(always)]
pub(super) fn prepare_cell_portable(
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
