//! The receding-horizon controller: `Q_0` paired with its evaluator, what
//! a companion computer runs. How it is built from a policy file lives with
//! the file formats; this is the run-time side.

use super::evaluator::{OutOfDomain, QEvaluator};
use super::schema::PolicyError;
use super::step_q::{check_decoupled, StepQ};
use crate::decoupled::DecoupledValues;
use crate::model::roll::RollSet;
use crate::model::state::{JointAction, State};
use std::sync::Arc;

/// The receding-horizon controller: always `mu_0`.
#[derive(Debug, Clone)]
pub struct Controller {
    pub(super) ev: QEvaluator,
    pub(super) q0: StepQ,
}

impl Controller {
    /// `Q_0` checked against the evaluator and, with features, its tables.
    pub(super) fn paired(
        ev: QEvaluator,
        q0: StepQ,
        d: Option<Arc<DecoupledValues>>,
    ) -> Result<Self, PolicyError> {
        let nt = q0.n_terms();
        q0.check(ev.sym.roll_pairs().len(), ev.partition.n_cells(), nt)?;
        check_decoupled(d.as_ref(), nt, ev.rolls.degrees())?;
        Ok(Controller {
            ev: ev.with_decoupled(d),
            q0,
        })
    }

    pub fn rolls(&self) -> &RollSet {
        &self.ev.rolls
    }

    /// `Q_0(z, u)` of every allowed joint action (diagnostics).
    pub fn action_values(&self, s: &State) -> Vec<(JointAction, f64)> {
        self.ev.action_values(&self.q0, s)
    }

    /// The roll setpoints `(u1, u2)` for a state.
    #[inline]
    pub fn decide(&self, s: &State) -> JointAction {
        self.ev.decide(&self.q0, s).0
    }

    /// The coordinates of `s` outside the policy's domain (the hull of its
    /// cells' boxes), in the caller's frame: `decide` clamps them. Headings
    /// are not checked: they wrap, and the mesh covers the whole circle.
    pub fn out_of_domain(&self, s: &State) -> Vec<OutOfDomain> {
        self.ev.out_of_domain(s)
    }
}
