//! The protocol's fixed numbers (run families, histogram grids, the
//! sample trajectory's length) and why an evaluation cannot run.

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
