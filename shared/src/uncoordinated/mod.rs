//! The uncoordinated baseline (SPEC 7): each UAV minimises its own
//! `trace(P_j)` by grid Monte Carlo value iteration on the single-UAV
//! target-centric state `(x, y, psir, r, v)` and flies its own
//! time-stationary `pi_0`, ignoring the other UAV.
//!
//! Recursion: `V_K(z) = g(z)`, `V_k(z) = g(z) + min_{u ∈ U(r)} (1/N_s) Σ_s
//! V_{k+1}(nearest(z'_s))` with `g = trace(P_j)` at the UAV's altitude and
//! `z'_s` the sampled successors, so `V_k` sums the `K - k + 1` stage costs of
//! SPEC 5. `pi_k` is the argmin (lowest roll index on ties).
//!
//! Speed. Given the grid heading, roll, action and target speed of a state,
//! a sampled successor (UAV trajectory and airspeed, target acceleration and
//! turn) moves the relative position by an affine map: rotate by the target's
//! turn and add an offset, while the new heading, speed and roll do not
//! depend on the position at all. So the `N_s` samples of a *combination*
//! (heading, roll, action, speed) are drawn once and serve every position of
//! the plane; a lookup is then two multiply-adds, a clamp and a round per
//! coordinate and a gather from the one plane of `V_{k+1}` the sample lands
//! in (33 KB at the paper's 91 x 91, so it stays in cache).
//!
//! Draws are fresh per step `k` (keyed by it): one shared sample set would
//! bias every step the same way, and drawing costs < 1% of a chunk.
//!
//! Reflection about the target's x-axis (`y -> -y`, `psir -> -psir`, `r ->
//! -r`, `u -> -u`) maps the problem to itself. When the roll library is
//! mirror-symmetric (the synthetic one is, by construction), a mirrored
//! sample is a sample of the mirrored state's successor law, so computing
//! one state of each mirror pair and copying the other is exact: the copy is
//! what an explicit computation with the mirrored draws gives, bit for bit
//! (tested), not merely equal in law. See [`MirrorMode`].
//!
//! Tables are `f32`: values reach ~3e5 m^2 and `f32` keeps ~6e-8 relative,
//! far below the Monte Carlo error, while a paper table is 68 MB, not 135.
//! Sums and comparisons are `f64`.

mod blob;
mod context;
mod grid;
mod policy;
mod problem;
mod sampler;
mod solve;
#[cfg(test)]
pub(crate) mod tests;

pub use blob::{ChunkBatch, StepTables};
pub use context::*;
pub use grid::{GridPoint, GridSpec};
pub use policy::AltitudePolicy;
pub use policy::UncoordinatedPolicy;
pub use problem::{NextTables, UncoordinatedStep};
pub use solve::{action_values, assemble, run_chunk, solve, solve_altitude};
