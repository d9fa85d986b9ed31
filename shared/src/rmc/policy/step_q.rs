//! One `Q_k` as stored: the coefficient table by (roll pair, cell, term,
//! slot), its shape checks, and the check that a `Q`'s term count comes
//! with the decoupled-value tables it reads. Shared by the file formats,
//! the evaluator and the controller, so it sits below all three.

use super::schema::PolicyError;
use super::slots::ACTION_SLOTS;
use crate::decoupled::{DecoupledValues, N_FEATURES};
use crate::regress::basis::N_BASIS;
use serde::{Deserialize, Serialize};
use std::sync::Arc;

/// Coefficients of one `Q_k` for every kept roll pair, cell and action slot.
/// Unallowed slots hold zeros and are never evaluated.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StepQ {
    pub k: usize,
    pub n_roll_pairs: usize,
    pub n_cells: usize,
    /// Index `((roll_pair * n_cells + cell) * n_terms + term) * ACTION_SLOTS + slot`:
    /// the 9 slots of one term are adjacent, so an argmin evaluates all
    /// actions in one pass with independent accumulators (vectorisable, and
    /// each slot's sum keeps its term order, so the bits do not change).
    /// Terms are the 36 basis functions, then the decoupled-value features
    /// when the job has them (SPEC 6.1): `n_terms` is 36 or 38, read off
    /// the length.
    pub coef: Vec<f64>,
}

impl StepQ {
    pub fn zeros(k: usize, n_roll_pairs: usize, n_cells: usize) -> Self {
        Self::zeros_with(k, n_roll_pairs, n_cells, N_BASIS)
    }

    /// Zeros with `n_terms` terms per slot (36, or 38 with features).
    pub fn zeros_with(k: usize, n_roll_pairs: usize, n_cells: usize, n_terms: usize) -> Self {
        StepQ {
            k,
            n_roll_pairs,
            n_cells,
            coef: vec![0.0; n_roll_pairs * n_cells * ACTION_SLOTS * n_terms],
        }
    }

    /// Terms per (roll pair, cell, slot): 36 basis functions, plus the
    /// features of a job that has them.
    #[inline(always)]
    pub fn n_terms(&self) -> usize {
        match self.n_roll_pairs * self.n_cells * ACTION_SLOTS {
            0 => N_BASIS,
            per => self.coef.len() / per,
        }
    }

    /// Block `b = roll pair index * n_cells + cell`: `nt x ACTION_SLOTS`,
    /// with `nt = self.n_terms()` (a division, so hot loops pass it in).
    #[inline(always)]
    pub(super) fn block_at(&self, b: usize, nt: usize) -> &[f64] {
        let len = nt * ACTION_SLOTS;
        &self.coef[b * len..(b + 1) * len]
    }

    /// The block of one (roll pair, cell).
    #[inline(always)]
    fn block(&self, rp: usize, cell: usize) -> &[f64] {
        self.block_at(rp * self.n_cells + cell, self.n_terms())
    }

    /// Sets one (roll pair, cell, slot): the basis coefficients, then the
    /// feature coefficients (`c.len() == n_terms`).
    pub fn set(&mut self, rp: usize, cell: usize, slot: usize, c: &[f64]) {
        let nt = self.n_terms();
        let o = (rp * self.n_cells + cell) * nt * ACTION_SLOTS;
        for (i, v) in c.iter().take(nt).enumerate() {
            self.coef[o + i * ACTION_SLOTS + slot] = *v;
        }
    }

    /// The 36 raw basis coefficients of one (roll pair, cell, slot).
    pub fn get(&self, rp: usize, cell: usize, slot: usize) -> [f64; N_BASIS] {
        let b = self.block(rp, cell);
        std::array::from_fn(|i| b[i * ACTION_SLOTS + slot])
    }

    pub(super) fn check(
        &self,
        n_roll_pairs: usize,
        n_cells: usize,
        n_terms: usize,
    ) -> Result<(), PolicyError> {
        if self.n_roll_pairs != n_roll_pairs || self.n_cells != n_cells {
            return Err(PolicyError::Invalid(format!(
                "Q_{} has {} roll pairs x {} cells, expected {n_roll_pairs} x {n_cells}",
                self.k, self.n_roll_pairs, self.n_cells
            )));
        }
        if self.coef.len() != n_roll_pairs * n_cells * ACTION_SLOTS * n_terms {
            return Err(PolicyError::Invalid(format!(
                "Q_{} has {} coefficients, expected {}",
                self.k,
                self.coef.len(),
                n_roll_pairs * n_cells * ACTION_SLOTS * n_terms
            )));
        }
        if let Some(i) = self.coef.iter().position(|c| !c.is_finite()) {
            return Err(PolicyError::Invalid(format!(
                "Q_{} coefficient {i} is not finite",
                self.k
            )));
        }
        Ok(())
    }
}

/// The decoupled-value tables a policy of `n_terms` terms per action
/// needs: none for 36, step 0's for 38.
pub(super) fn check_decoupled(
    d: Option<&Arc<DecoupledValues>>,
    n_terms: usize,
    roll_set_deg: &[f64],
) -> Result<(), PolicyError> {
    match (n_terms, d) {
        (N_BASIS, None) => Ok(()),
        (N_BASIS, Some(_)) => Err(PolicyError::Invalid(
            "decoupled-value tables in a policy without decoupled-value features".into(),
        )),
        (t, Some(d)) if t == N_BASIS + N_FEATURES => {
            if !d.covers(0) || d.tables.len() != 1 {
                return Err(PolicyError::Invalid(
                    "the decoupled-value tables are not those of Q_0 alone".into(),
                ));
            }
            d.check_grid(roll_set_deg, 1)
                .map_err(|e| PolicyError::Invalid(e.to_string()))
        }
        (t, None) if t == N_BASIS + N_FEATURES => Err(PolicyError::Invalid(
            "a policy with decoupled-value features carries no decoupled-value tables".into(),
        )),
        (t, _) => Err(PolicyError::Invalid(format!(
            "{t} terms per action, expected {N_BASIS} or {}",
            N_BASIS + N_FEATURES
        ))),
    }
}
