//! The evaluation protocol of SPEC 8 as plain functions (no CLI, no files).
//!
//! [`evaluate`] runs every strategy of a list on common random numbers:
//! steady-state run `i` draws its initial condition and every transition
//! from [`run_stream`]`(seed, 0, i)` and transient run `i` from
//! `run_stream(seed, 1, i)`, whatever the strategy, and the kernel consumes
//! the same draws per step for any action, so the same run index means the
//! same initial condition and the same target trajectory (tested).
//!
//! Memory. A run keeps only what the summary and the figures need: its
//! time averages ([`RunStats`], needed for paired differences and the
//! histogram of time-averaged cost) and its contributions to fixed-bin
//! histograms (per-step cost on a fine log grid, separation angle, the
//! joint ranges), so the steady state needs O(N) memory, not O(N x steps).
//! Per-step quantiles therefore come from the log histogram: the nearest-
//! rank order statistic is located to within its bin and reported as the
//! bin's geometric midpoint, a relative error below `COST_BIN_WIDTH / 2`
//! (0.05%). Transient quantiles are exact: the transient keeps its
//! `runs x steps` matrix (SPEC: a couple of minutes, 24 MB at N = 50,000).
//! Raw per-step records are kept only on request ([`EvalPlan::keep_steps`]).
//!
//! [`agreement`] is the policy-iteration diagnostic: a candidate's actions
//! against rollout's on the candidate's own closed-loop states.
//!
//! [`Summary`] and [`FigureData`] are both derived from [`EvalResults`]
//! and nothing else; the figures are drawn from `FigureData` alone.

mod agreement;
mod evaluate;
mod figures;
mod histogram;
mod plan;
mod protocol;
mod runs;
mod summary;
#[cfg(test)]
mod tests;

pub use agreement::*;
pub use evaluate::*;
pub use figures::*;
pub use histogram::*;
pub use plan::*;
pub use protocol::*;
pub use runs::*;
pub use summary::*;
