//! Layer `strategy`: whatever picks roll setpoints in closed loop. The
//! [`Strategy`] trait is stated here, below every strategy and every
//! adapter that makes a policy one (`fitted`, `uncoordinated`), so no
//! policy module knows how it is flown. `closed_loop` runs a strategy on
//! common random numbers; `registry` builds one by name.

use crate::model::state::{JointAction, State};

pub mod closed_loop;
pub mod fitted;
pub mod registry;
pub mod rollout;
pub mod standoff;
pub mod uncoordinated;

/// Anything that picks roll setpoints for a state.
pub trait Strategy: Sync {
    fn name(&self) -> &str;
    /// The joint action at `step` of run `run` (ids make own draws reproducible).
    fn decide(&self, s: &State, run: u64, step: usize) -> JointAction;
}
