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

/// The coordinates a strategy's domain bounds, in the order of the bits
/// of [`Strategy::outside_domain`] (the caller's frame; headings wrap and
/// are never outside).
pub const DOMAIN_FIELDS: [&str; 5] = ["x1", "y1", "x2", "y2", "v"];

/// The bit of [`DOMAIN_FIELDS`] named `field` (0 for another name).
pub fn domain_bit(field: &str) -> u8 {
    DOMAIN_FIELDS
        .iter()
        .position(|f| *f == field)
        .map_or(0, |i| 1 << i)
}

/// Anything that picks roll setpoints for a state.
pub trait Strategy: Sync {
    fn name(&self) -> &str;
    /// The joint action at `step` of run `run` (ids make own draws reproducible).
    fn decide(&self, s: &State, run: u64, step: usize) -> JointAction;
    /// The coordinates of `s` outside the domain the strategy decides
    /// from (bits of [`DOMAIN_FIELDS`]): a fitted policy's cells, a
    /// baseline's grid; there it clamps, so its decisions are
    /// extrapolations. 0 for strategies that decide from any state.
    fn outside_domain(&self, _s: &State) -> u8 {
        0
    }
}
