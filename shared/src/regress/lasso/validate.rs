//! What a fit refuses and why: the error type and the checks of shapes,
//! finiteness and the penalty, run before any O(n) work. Separate from the
//! arithmetic so the design, the solver and the fit share one error type.

use crate::regress::basis::{N_BASIS, N_CHI};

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

/// Checks shapes and finiteness of the raw inputs.
pub(super) fn validate(chi: &[[f64; N_CHI]], y: &[f64]) -> Result<(), FitError> {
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
pub(super) fn check_lambda(lambda: f64) -> Result<(), FitError> {
    if lambda.is_finite() && lambda >= 0.0 {
        Ok(())
    } else {
        Err(FitError::InvalidLambda(lambda))
    }
}

/// Enough points for the basis, all finite (what a [`CellDesign`] needs).
///
/// [`CellDesign`]: super::CellDesign
pub(super) fn validate_points(chi: &[[f64; N_CHI]]) -> Result<(), FitError> {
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

pub(super) fn validate_response(y: &[f64]) -> Result<(), FitError> {
    if let Some(row) = y.iter().position(|v| !v.is_finite()) {
        return Err(FitError::NonFiniteResponse { row });
    }
    Ok(())
}
