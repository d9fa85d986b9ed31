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
//! [`Summary`] and [`FigureData`] are both derived from [`EvalResults`]
//! and nothing else; the figures are drawn from `FigureData` alone.

use crate::closed_loop::{initial_condition, run_closed_loop, run_stream, Strategy};
use crate::config::Config;
use crate::gec::CostKind;
use crate::kernel::TransitionKernel;
use crate::roll::RollSet;
use crate::state::{State, UavRel};
use crate::target::TargetState;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

/// Experiment id of the steady state (its streams are those of
/// `closed_loop::simulate_runs`).
pub const STEADY: u64 = 0;
/// Experiment id of the transient.
pub const TRANSIENT: u64 = 1;
/// Added to a transient run's index when it is passed to a strategy, so a
/// strategy's own draws (greedy lookahead) differ from the steady state's.
pub const TRANSIENT_RUN_OFFSET: u64 = 1 << 40;

/// Lower edge of the per-step cost histogram, m^2 (below any reachable
/// cost: overhead at 40 m both cameras give about 4 m^2).
pub const COST_HIST_LO: f64 = 0.1;
/// Upper edge, m^2; costs above are counted as overflow.
pub const COST_HIST_HI: f64 = 1e8;
/// Width of a per-step cost bin in `ln(cost)` (0.1% relative).
pub const COST_BIN_WIDTH: f64 = 1e-3;
/// Separation-angle bins over [0, 180] deg.
pub const GAMMA_BINS: usize = 36;
/// Bins per axis of the joint (rho_1, rho_2) histogram.
pub const RANGE_BINS: usize = 70;
/// Bins of the time-averaged cost histogram (log-spaced).
pub const MEAN_COST_BINS: usize = 40;
/// Target number of bins of the coarse per-step cost histogram.
pub const STEP_COST_DISPLAY_BINS: usize = 60;
/// Length of the sample trajectory, s (SPEC 8: 3 minutes).
pub const SAMPLE_SECONDS: f64 = 180.0;

/// Why an evaluation cannot run.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum EvalError {
    #[error("evaluation setting `{field}`: {rule}")]
    Invalid { field: &'static str, rule: String },
    #[error("no strategies to evaluate")]
    NoStrategies,
    #[error("two strategies are named `{0}`")]
    DuplicateName(String),
}

mod evaluate;
mod figures;
mod histogram;
mod plan;
mod runs;
mod summary;
#[cfg(test)]
mod tests;

pub use evaluate::*;
pub use figures::*;
pub use histogram::*;
pub use plan::*;
pub use runs::*;
pub use summary::*;
