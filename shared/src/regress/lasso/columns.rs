//! The column layout every stage of a fit shares (penalised columns, work
//! matrix, feature columns) and the tolerances that screen columns out: the
//! bottom of the lasso's files, so each of them can name these without
//! naming the others.

use crate::regress::basis::N_BASIS;

/// Unpenalised feature columns a fit may carry besides the basis (SPEC
/// 6.1's decoupled values: one per UAV). Stated here, where the columns
/// are projected out of the Gram, so the regression does not depend on
/// the layer that computes them.
pub const N_FEATURES: usize = 2;

/// Penalised (non-intercept) columns.
pub(super) const P: usize = N_BASIS - 1;
/// Columns of the work matrix: the 35 basis columns and the response.
pub(super) const NC: usize = N_BASIS;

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

/// True if a column with this mean and population std is constant up to
/// rounding.
pub(super) fn is_constant(mean: f64, sd: f64) -> bool {
    sd.is_nan() || sd <= CONST_TOL * mean.abs()
}
