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

/// What to run. [`EvalPlan::from_config`] gives SPEC 8 with the config's
/// numbers; callers override fields (runs, seed, ...) and [`evaluate`]
/// validates.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EvalPlan {
    pub seed: u64,
    /// Steady-state runs `N`.
    pub runs: usize,
    /// Steps per steady-state run.
    pub steps: usize,
    /// Steps dropped before averaging.
    pub warmup: usize,
    pub transient_runs: usize,
    /// Steps of each transient run (the warm-up: what the steady state drops).
    pub transient_steps: usize,
    /// Transient start `(x1, y1, psir1_deg, r1_deg, x2, y2, psir2_deg, r2_deg, v)`.
    pub transient_z0: [f64; 9],
    /// m^2.
    pub cost_threshold: f64,
    /// Control period, s.
    pub ts: f64,
    /// Steady-state run recorded in the world frame for the sample figures.
    pub sample_run: u64,
    /// Steps of that record.
    pub sample_steps: usize,
    /// Upper edge of both axes of the joint range histogram, m.
    pub range_max: f64,
    /// Keep every steady step's record and every transient cost (for dumps
    /// and tests; `runs x steps` memory).
    pub keep_steps: bool,
}

impl EvalPlan {
    pub fn from_config(cfg: &Config) -> Self {
        let e = &cfg.evaluation;
        let standoff = crate::standoff::StandoffStrategy::new(cfg);
        let widest = (cfg.mesh.rho_mean + cfg.mesh.truncation * cfg.mesh.rho_std).max(standoff.max_radius());
        EvalPlan {
            seed: cfg.seed,
            runs: e.runs,
            steps: e.steps,
            warmup: e.warmup,
            transient_runs: e.transient_runs,
            transient_steps: e.warmup.max(1),
            transient_z0: e.transient_z0,
            cost_threshold: e.cost_threshold,
            ts: cfg.timing.ts,
            sample_run: 0,
            sample_steps: ((SAMPLE_SECONDS / cfg.timing.ts).ceil() as usize).min(e.steps),
            // Whole 50 m, with room beyond the widest orbit or mesh radius.
            range_max: 50.0 * (1.5 * widest / 50.0).ceil(),
            keep_steps: false,
        }
    }

    pub fn validate(&self) -> Result<(), EvalError> {
        let bad = |field, rule: &str| {
            Err(EvalError::Invalid {
                field,
                rule: rule.to_string(),
            })
        };
        if self.runs == 0 {
            return bad("runs", "must be at least 1");
        }
        if self.warmup >= self.steps {
            return bad("warmup", "must be below steps");
        }
        if self.transient_runs == 0 {
            return bad("transient_runs", "must be at least 1");
        }
        if self.transient_steps == 0 {
            return bad("transient_steps", "must be at least 1");
        }
        if !(self.ts > 0.0 && self.ts.is_finite()) {
            return bad("ts", "must be a positive number of seconds");
        }
        if !self.cost_threshold.is_finite() {
            return bad("cost_threshold", "must be a finite number of m^2");
        }
        if !(self.range_max > 0.0 && self.range_max.is_finite()) {
            return bad("range_max", "must be a positive number of metres");
        }
        if self.sample_run >= self.runs as u64 {
            return bad("sample_run", "must be one of the steady-state runs");
        }
        if self.sample_steps > self.steps {
            return bad("sample_steps", "must not exceed steps");
        }
        Ok(())
    }

    /// Steps averaged per steady-state run.
    pub fn steady_steps(&self) -> usize {
        self.steps - self.warmup
    }

    /// The transient start as a state (rolls must be in `rolls`; a config
    /// that passed validation guarantees it).
    pub fn transient_start(&self, rolls: &RollSet) -> Result<State, EvalError> {
        let z = &self.transient_z0;
        let roll = |deg: f64| {
            rolls.index_of_deg(deg).ok_or(EvalError::Invalid {
                field: "transient_z0",
                rule: format!("roll {deg} deg is not in the roll set"),
            })
        };
        Ok(State {
            uav: [
                UavRel {
                    x: z[0],
                    y: z[1],
                    psi: crate::wrap_angle(z[2].to_radians()),
                    roll: roll(z[3])?,
                },
                UavRel {
                    x: z[4],
                    y: z[5],
                    psi: crate::wrap_angle(z[6].to_radians()),
                    roll: roll(z[7])?,
                },
            ],
            v: z[8],
        })
    }
}

/// Time averages of one steady-state run (over the steps after warm-up).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunStats {
    pub run: u64,
    /// Mean plain cost `g`, m^2.
    pub mean_cost: f64,
    /// Mean separation angle, rad.
    pub mean_gamma: f64,
    /// Mean planar distances, m.
    pub mean_rho: [f64; 2],
    /// Steps with cost above the threshold.
    pub over_threshold: u32,
    /// Largest per-step cost, m^2.
    pub max_cost: f64,
}

/// One step's record: the state after the step.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct StepRecord {
    pub cost: f64,
    pub rho: [f64; 2],
    /// Separation angle, rad.
    pub gamma: f64,
}

impl StepRecord {
    fn of(s: &State, cost: f64) -> Self {
        StepRecord {
            cost,
            rho: [s.uav[0].range(), s.uav[1].range()],
            gamma: s.separation(),
        }
    }
}

/// A run in the world frame: x east, y north (m), headings counter-
/// clockwise from east (rad). Index 0 is the start, index t the state
/// after step t.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SampleRun {
    pub strategy: String,
    pub run: u64,
    /// s.
    pub time: Vec<f64>,
    /// Target `(x, y, heading, speed)`.
    pub target: Vec<[f64; 4]>,
    /// Per UAV `(x, y, heading, roll state in deg)`.
    pub uav: [Vec<[f64; 4]>; 2],
    pub rho: Vec<[f64; 2]>,
    /// rad.
    pub gamma: Vec<f64>,
    /// m^2.
    pub cost: Vec<f64>,
}

impl SampleRun {
    fn new(strategy: &str, run: u64) -> Self {
        SampleRun {
            strategy: strategy.to_string(),
            run,
            time: Vec::new(),
            target: Vec::new(),
            uav: [Vec::new(), Vec::new()],
            rho: Vec::new(),
            gamma: Vec::new(),
            cost: Vec::new(),
        }
    }

    fn push(&mut self, time: f64, t: &TargetState, s: &State, cost: f64, rolls: &RollSet) {
        self.time.push(time);
        self.target.push([t.x, t.y, t.psi, t.v]);
        for j in 0..2 {
            let p = s.uav[j].to_world(t);
            self.uav[j].push([p.x, p.y, p.psi, rolls.deg(p.roll)]);
        }
        let r = StepRecord::of(s, cost);
        self.rho.push(r.rho);
        self.gamma.push(r.gamma);
        self.cost.push(cost);
    }

    pub fn len(&self) -> usize {
        self.time.len()
    }

    pub fn is_empty(&self) -> bool {
        self.time.is_empty()
    }
}

/// The target's world start of every recorded run: at the origin heading
/// east (the target-centric state fixes everything else).
fn target_start(s: &State) -> TargetState {
    TargetState {
        x: 0.0,
        y: 0.0,
        psi: 0.0,
        v: s.v,
    }
}

/// The steady-state initial condition of run `run` and its stream, ready
/// for the first transition (what `simulate_runs` does).
fn steady_start(cfg: &Config, rolls: &RollSet, seed: u64, run: u64) -> (State, crate::rng::Stream) {
    let mut rng = run_stream(seed, STEADY, run);
    let s = initial_condition(cfg, rolls, &mut rng);
    (s, rng)
}

/// One steady-state run of `steps` steps recorded in the world frame
/// (`tandem simulate`; also the sample run of [`evaluate`], same bits).
pub fn sample_run(
    cfg: &Config,
    kernel: &TransitionKernel,
    strategy: &dyn Strategy,
    seed: u64,
    run: u64,
    steps: usize,
) -> SampleRun {
    let rolls = &kernel.uav.rolls;
    let (s0, mut rng) = steady_start(cfg, rolls, seed, run);
    let mut rec = SampleRun::new(strategy.name(), run);
    let t0 = target_start(&s0);
    rec.push(0.0, &t0, &s0, kernel.cost(CostKind::Plain, &s0), rolls);
    let ts = cfg.timing.ts;
    run_closed_loop(kernel, strategy, &mut rng, run, s0, steps, Some(t0), &mut |v| {
        if let Some(t) = &v.target {
            rec.push((v.step + 1) as f64 * ts, t, v.state, v.cost, rolls);
        }
    });
    rec
}

/// Counts on a log grid: bin k holds `[lo e^{k w}, lo e^{(k+1) w})`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LogHistogram {
    pub lo: f64,
    pub width: f64,
    pub counts: Vec<u64>,
    /// Values below `lo`.
    pub underflow: u64,
    /// Values at or above the top edge, and non-finite values.
    pub overflow: u64,
}

impl LogHistogram {
    pub fn new(lo: f64, hi: f64, width: f64) -> Self {
        let n = (crate::trig::ln(hi / lo) / width).ceil() as usize;
        LogHistogram {
            lo,
            width,
            counts: vec![0; n],
            underflow: 0,
            overflow: 0,
        }
    }

    /// Lower edge of bin `k` (k = len gives the top edge).
    pub fn edge(&self, k: usize) -> f64 {
        self.lo * crate::trig::exp(k as f64 * self.width)
    }

    pub fn add(&mut self, x: f64) {
        if !x.is_finite() {
            self.overflow += 1;
        } else if x < self.lo {
            self.underflow += 1;
        } else {
            let k = (crate::trig::ln(x / self.lo) / self.width) as usize;
            match self.counts.get_mut(k) {
                Some(c) => *c += 1,
                None => self.overflow += 1,
            }
        }
    }

    fn merge(&mut self, o: &LogHistogram) {
        for (a, b) in self.counts.iter_mut().zip(&o.counts) {
            *a += b;
        }
        self.underflow += o.underflow;
        self.overflow += o.overflow;
    }

    pub fn total(&self) -> u64 {
        self.underflow + self.overflow + self.counts.iter().sum::<u64>()
    }

    /// The nearest-rank `p`-quantile `x_(ceil(p n))`, as its bin's
    /// geometric midpoint (`lo` or `+inf` when it falls outside the grid).
    pub fn quantile(&self, p: f64) -> f64 {
        let n = self.total();
        if n == 0 {
            return f64::NAN;
        }
        let rank = ((p * n as f64).ceil() as u64).clamp(1, n);
        let mut seen = self.underflow;
        if rank <= seen {
            return self.lo;
        }
        for (k, &c) in self.counts.iter().enumerate() {
            seen += c;
            if rank <= seen {
                return self.lo * crate::trig::exp((k as f64 + 0.5) * self.width);
            }
        }
        f64::INFINITY
    }
}

/// Counts on a uniform 2-D grid over `[0, max)^2`, row-major in `rho_1`
/// (index `i * bins + j` for `rho_1` bin i and `rho_2` bin j).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Histogram2d {
    pub max: f64,
    pub bins: usize,
    pub counts: Vec<u64>,
    /// Pairs with either coordinate outside the grid.
    pub outside: u64,
}

impl Histogram2d {
    fn new(max: f64, bins: usize) -> Self {
        Histogram2d {
            max,
            bins,
            counts: vec![0; bins * bins],
            outside: 0,
        }
    }

    fn add(&mut self, a: f64, b: f64) {
        let k = |x: f64| {
            let f = x / self.max * self.bins as f64;
            if (0.0..self.bins as f64).contains(&f) {
                Some(f as usize)
            } else {
                None
            }
        };
        match (k(a), k(b)) {
            (Some(i), Some(j)) => self.counts[i * self.bins + j] += 1,
            _ => self.outside += 1,
        }
    }

    fn merge(&mut self, o: &Histogram2d) {
        for (a, b) in self.counts.iter_mut().zip(&o.counts) {
            *a += b;
        }
        self.outside += o.outside;
    }

    pub fn total(&self) -> u64 {
        self.outside + self.counts.iter().sum::<u64>()
    }
}

/// Transient statistics at times `t = 0, Ts, ..., transient_steps Ts`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TransientStats {
    pub strategy: String,
    pub runs: usize,
    /// s.
    pub time: Vec<f64>,
    /// Mean of `g` and its 95% interval `mean ± 1.96 SE`, m^2.
    pub mean: Vec<f64>,
    pub mean_lo: Vec<f64>,
    pub mean_hi: Vec<f64>,
    /// Nearest-rank 98th percentile and its distribution-free 95% interval
    /// `[x_(l), x_(u)]` from the exact binomial law of the rank, m^2.
    pub p98: Vec<f64>,
    pub p98_lo: Vec<f64>,
    pub p98_hi: Vec<f64>,
}

/// Everything one strategy's evaluation produced.
#[derive(Debug, Clone, PartialEq)]
pub struct StrategyResults {
    pub name: String,
    /// Steady-state runs, in run order.
    pub runs: Vec<RunStats>,
    /// Per-step cost of every steady step.
    pub step_cost: LogHistogram,
    /// Separation angle of every steady step, [`GAMMA_BINS`] bins over [0, pi].
    pub gamma: Vec<u64>,
    pub ranges: Histogram2d,
    /// World-frame record of the plan's sample run.
    pub sample: SampleRun,
    pub transient: TransientStats,
    /// With `keep_steps`: each run's steady steps, in run order.
    pub steps: Option<Vec<Vec<StepRecord>>>,
    /// With `keep_steps`: each transient run's costs after steps 1..=T.
    pub transient_costs: Option<Vec<Vec<f64>>>,
}

/// The output of [`evaluate`].
#[derive(Debug, Clone, PartialEq)]
pub struct EvalResults {
    pub plan: EvalPlan,
    /// In the order given; the first is the reference of the paired differences.
    pub strategies: Vec<StrategyResults>,
}

/// Accumulator of a batch of steady-state runs.
struct Acc {
    runs: Vec<RunStats>,
    steps: Vec<(u64, Vec<StepRecord>)>,
    step_cost: LogHistogram,
    gamma: Vec<u64>,
    ranges: Histogram2d,
    sample: Option<SampleRun>,
}

impl Acc {
    fn new(plan: &EvalPlan) -> Self {
        Acc {
            runs: Vec::new(),
            steps: Vec::new(),
            step_cost: LogHistogram::new(COST_HIST_LO, COST_HIST_HI, COST_BIN_WIDTH),
            gamma: vec![0; GAMMA_BINS],
            ranges: Histogram2d::new(plan.range_max, RANGE_BINS),
            sample: None,
        }
    }

    fn merge(mut self, mut o: Acc) -> Acc {
        self.runs.append(&mut o.runs);
        self.steps.append(&mut o.steps);
        self.step_cost.merge(&o.step_cost);
        for (a, b) in self.gamma.iter_mut().zip(&o.gamma) {
            *a += b;
        }
        self.ranges.merge(&o.ranges);
        self.sample = self.sample.or(o.sample);
        self
    }
}

/// Separation-angle bin of `gamma` (rad, in [0, pi]).
pub fn gamma_bin(gamma: f64) -> usize {
    let f = gamma / std::f64::consts::PI * GAMMA_BINS as f64;
    (f.max(0.0) as usize).min(GAMMA_BINS - 1)
}

fn steady_run(
    cfg: &Config,
    kernel: &TransitionKernel,
    strategy: &dyn Strategy,
    plan: &EvalPlan,
    run: u64,
    acc: &mut Acc,
) {
    let rolls = &kernel.uav.rolls;
    let (s0, mut rng) = steady_start(cfg, rolls, plan.seed, run);
    let is_sample = run == plan.sample_run;
    let mut sample = SampleRun::new(strategy.name(), run);
    let t0 = target_start(&s0);
    if is_sample {
        sample.push(0.0, &t0, &s0, kernel.cost(CostKind::Plain, &s0), rolls);
    }
    let mut kept = Vec::with_capacity(if plan.keep_steps { plan.steady_steps() } else { 0 });
    let (mut sum_c, mut sum_g, mut sum_r, mut over, mut max_c) = (0.0, 0.0, [0.0; 2], 0u32, 0.0f64);
    run_closed_loop(
        kernel,
        strategy,
        &mut rng,
        run,
        s0,
        plan.steps,
        is_sample.then_some(t0),
        &mut |v| {
            if let Some(t) = v.target.as_ref().filter(|_| v.step < plan.sample_steps) {
                sample.push((v.step + 1) as f64 * plan.ts, t, v.state, v.cost, rolls);
            }
            // Steps warmup+1 ..= steps (cost after the transition).
            if v.step < plan.warmup {
                return;
            }
            let r = StepRecord::of(v.state, v.cost);
            sum_c += r.cost;
            sum_g += r.gamma;
            sum_r[0] += r.rho[0];
            sum_r[1] += r.rho[1];
            // NaN (a refused transition) counts as over, like an overflow.
            if r.cost > plan.cost_threshold || r.cost.is_nan() {
                over += 1;
            }
            max_c = max_c.max(r.cost);
            acc.step_cost.add(r.cost);
            acc.gamma[gamma_bin(r.gamma)] += 1;
            acc.ranges.add(r.rho[0], r.rho[1]);
            if plan.keep_steps {
                kept.push(r);
            }
        },
    );
    let n = plan.steady_steps() as f64;
    acc.runs.push(RunStats {
        run,
        mean_cost: sum_c / n,
        mean_gamma: sum_g / n,
        mean_rho: [sum_r[0] / n, sum_r[1] / n],
        over_threshold: over,
        max_cost: max_c,
    });
    if plan.keep_steps {
        acc.steps.push((run, kept));
    }
    if is_sample {
        acc.sample = Some(sample);
    }
}

/// Exact binomial ranks `(l, u)` (1-based) with `P(l <= B < u) >= 0.95`
/// for `B ~ Bin(n, p)`, the number of samples below the true p-quantile:
/// `[x_(l), x_(u)]` is then a 95% interval for it.
pub fn quantile_ci_ranks(n: usize, p: f64) -> (usize, usize) {
    // CDF by summing the pmf in log space (lgamma), once per n.
    let nf = n as f64;
    let lp = crate::trig::ln(p);
    let lq = crate::trig::ln(1.0 - p);
    let ln_n1 = libm::lgamma(nf + 1.0);
    let mut cdf = Vec::with_capacity(n + 1);
    let mut acc = 0.0;
    for k in 0..=n {
        let kf = k as f64;
        let lpmf = ln_n1 - libm::lgamma(kf + 1.0) - libm::lgamma(nf - kf + 1.0) + kf * lp + (nf - kf) * lq;
        acc += crate::trig::exp(lpmf);
        cdf.push(acc);
    }
    // l: largest with P(B <= l - 1) <= 0.025; u: smallest with P(B <= u - 1) >= 0.975.
    let mut l = 1;
    for k in 1..=n {
        if cdf[k - 1] <= 0.025 {
            l = k;
        }
    }
    let u = (1..=n).find(|&k| cdf[k - 1] >= 0.975).unwrap_or(n);
    (l.max(1), u.clamp(l.max(1), n))
}

/// Mean, 95% interval, nearest-rank p98 and its interval of one column.
fn column_stats(col: &mut [f64], ranks: (usize, usize)) -> [f64; 6] {
    let n = col.len();
    let mean = col.iter().sum::<f64>() / n as f64;
    let var = col.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n as f64 - 1.0).max(1.0);
    let se = (var / n as f64).sqrt();
    col.sort_by(f64::total_cmp);
    let at = |rank: usize| col[rank.clamp(1, n) - 1];
    let p98 = at(nearest_rank(n, 0.98));
    [
        mean,
        mean - 1.96 * se,
        mean + 1.96 * se,
        p98,
        at(ranks.0),
        at(ranks.1),
    ]
}

/// `ceil(p n)`, at least 1.
pub fn nearest_rank(n: usize, p: f64) -> usize {
    ((p * n as f64).ceil() as usize).clamp(1, n.max(1))
}

fn transient(
    kernel: &TransitionKernel,
    strategy: &dyn Strategy,
    plan: &EvalPlan,
    z0: State,
    progress: &(dyn Fn(u64) + Sync),
) -> (TransientStats, Option<Vec<Vec<f64>>>) {
    let t = plan.transient_steps;
    let rows: Vec<Vec<f64>> = (0..plan.transient_runs as u64)
        .into_par_iter()
        .map(|i| {
            let mut rng = run_stream(plan.seed, TRANSIENT, i);
            let mut c = Vec::with_capacity(t);
            run_closed_loop(
                kernel,
                strategy,
                &mut rng,
                TRANSIENT_RUN_OFFSET + i,
                z0,
                t,
                None,
                &mut |v| c.push(v.cost),
            );
            progress(1);
            c
        })
        .collect();
    let n = rows.len();
    let ranks = quantile_ci_ranks(n, 0.98);
    let c0 = kernel.cost(CostKind::Plain, &z0);
    let mut st = TransientStats {
        strategy: strategy.name().to_string(),
        runs: n,
        time: vec![0.0],
        mean: vec![c0],
        mean_lo: vec![c0],
        mean_hi: vec![c0],
        p98: vec![c0],
        p98_lo: vec![c0],
        p98_hi: vec![c0],
    };
    let mut col = vec![0.0; n];
    for k in 0..t {
        for (x, r) in col.iter_mut().zip(&rows) {
            *x = r[k];
        }
        let [m, ml, mh, p, pl, ph] = column_stats(&mut col, ranks);
        st.time.push((k + 1) as f64 * plan.ts);
        st.mean.push(m);
        st.mean_lo.push(ml);
        st.mean_hi.push(mh);
        st.p98.push(p);
        st.p98_lo.push(pl);
        st.p98_hi.push(ph);
    }
    (st, plan.keep_steps.then_some(rows))
}

/// Runs the SPEC 8 protocol for every strategy (steady state, transient,
/// sample run), runs in parallel on rayon. `progress(n)` is called as runs
/// finish; there are `strategies.len() * (runs + transient_runs)` in all.
/// Results do not depend on the thread count.
pub fn evaluate(
    cfg: &Config,
    kernel: &TransitionKernel,
    strategies: &[&dyn Strategy],
    plan: &EvalPlan,
    progress: &(dyn Fn(u64) + Sync),
) -> Result<EvalResults, EvalError> {
    plan.validate()?;
    if strategies.is_empty() {
        return Err(EvalError::NoStrategies);
    }
    for (i, s) in strategies.iter().enumerate() {
        if strategies[..i].iter().any(|o| o.name() == s.name()) {
            return Err(EvalError::DuplicateName(s.name().to_string()));
        }
    }
    let z0 = plan.transient_start(&kernel.uav.rolls)?;
    let mut out = Vec::with_capacity(strategies.len());
    for &strategy in strategies {
        let acc = (0..plan.runs as u64)
            .into_par_iter()
            .fold(
                || Acc::new(plan),
                |mut acc, i| {
                    steady_run(cfg, kernel, strategy, plan, i, &mut acc);
                    progress(1);
                    acc
                },
            )
            .reduce(|| Acc::new(plan), Acc::merge);
        let Acc {
            mut runs,
            mut steps,
            step_cost,
            gamma,
            ranges,
            sample,
        } = acc;
        runs.sort_by_key(|r| r.run);
        steps.sort_by_key(|s| s.0);
        let (transient, transient_costs) = transient(kernel, strategy, plan, z0, progress);
        out.push(StrategyResults {
            name: strategy.name().to_string(),
            runs,
            step_cost,
            gamma,
            ranges,
            // validate() puts the sample run among the runs.
            sample: sample.unwrap_or_else(|| SampleRun::new(strategy.name(), plan.sample_run)),
            transient,
            steps: plan.keep_steps.then(|| steps.into_iter().map(|s| s.1).collect()),
            transient_costs,
        });
    }
    Ok(EvalResults {
        plan: plan.clone(),
        strategies: out,
    })
}

/// Per-strategy lines of the summary.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StrategySummary {
    pub name: String,
    pub runs: usize,
    /// Steps averaged per run.
    pub steps_per_run: usize,
    /// Mean over runs of the time-averaged cost, m^2.
    pub mean: f64,
    /// Standard deviation of the time-averaged cost over runs, m^2.
    pub std: f64,
    /// Standard error of `mean`, m^2.
    pub se: f64,
    /// Median and 98th percentile of the per-step cost, m^2.
    pub p50_step: f64,
    pub p98_step: f64,
    /// Fraction of steps with cost above the threshold.
    pub over_threshold_freq: f64,
    pub mean_gamma_deg: f64,
    pub mean_rho1: f64,
    pub mean_rho2: f64,
}

/// `reference - baseline` of the time-averaged cost, paired on run index.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PairedDifference {
    pub reference: String,
    pub baseline: String,
    pub runs: usize,
    /// m^2 (negative: the reference is better).
    pub mean: f64,
    pub se: f64,
}

/// The evaluation's numbers (`summary.json`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Summary {
    /// Free-form labels the caller adds (job, policy digest, ...).
    pub labels: BTreeMap<String, String>,
    pub plan: EvalPlan,
    pub strategies: Vec<StrategySummary>,
    pub paired: Vec<PairedDifference>,
    /// The decoupled reference: the best (lowest mean) of the strategies
    /// [`Summary::set_reference`] was offered, e.g. uncoordinated baselines
    /// trained at several horizons.
    #[serde(default)]
    pub reference: Option<String>,
    /// `strategy - reference` for every other strategy.
    #[serde(default)]
    pub vs_reference: Vec<PairedDifference>,
}

/// `a - b` of the time-averaged cost, paired on run index.
fn paired_difference(a: &StrategyResults, b: &StrategyResults) -> PairedDifference {
    let d = a.runs.iter().zip(&b.runs).map(|(x, y)| x.mean_cost - y.mean_cost);
    let (mean, std, n) = mean_std(d);
    PairedDifference {
        reference: a.name.clone(),
        baseline: b.name.clone(),
        runs: n,
        mean,
        se: std / (n as f64).sqrt(),
    }
}

fn mean_std(x: impl Iterator<Item = f64> + Clone) -> (f64, f64, usize) {
    let n = x.clone().count();
    let m = x.clone().sum::<f64>() / n.max(1) as f64;
    let v = x.map(|y| (y - m).powi(2)).sum::<f64>() / (n as f64 - 1.0).max(1.0);
    (m, v.sqrt(), n)
}

impl Summary {
    pub fn new(r: &EvalResults) -> Self {
        let steady = r.plan.steady_steps();
        let strategies = r
            .strategies
            .iter()
            .map(|s| {
                let (mean, std, n) = mean_std(s.runs.iter().map(|x| x.mean_cost));
                let avg = |f: &dyn Fn(&RunStats) -> f64| s.runs.iter().map(f).sum::<f64>() / n.max(1) as f64;
                let over: u64 = s.runs.iter().map(|x| x.over_threshold as u64).sum();
                StrategySummary {
                    name: s.name.clone(),
                    runs: n,
                    steps_per_run: steady,
                    mean,
                    std,
                    se: std / (n as f64).sqrt(),
                    p50_step: s.step_cost.quantile(0.5),
                    p98_step: s.step_cost.quantile(0.98),
                    over_threshold_freq: over as f64 / (n * steady).max(1) as f64,
                    mean_gamma_deg: avg(&|x| x.mean_gamma).to_degrees(),
                    mean_rho1: avg(&|x| x.mean_rho[0]),
                    mean_rho2: avg(&|x| x.mean_rho[1]),
                }
            })
            .collect();
        let paired = match r.strategies.split_first() {
            Some((first, rest)) => rest.iter().map(|b| paired_difference(first, b)).collect(),
            None => Vec::new(),
        };
        Summary {
            labels: BTreeMap::new(),
            plan: r.plan.clone(),
            strategies,
            paired,
            reference: None,
            vs_reference: Vec::new(),
        }
    }

    /// Makes the best (lowest mean time-averaged cost) of `candidates` the
    /// reference and pairs every other strategy against it. Names that are
    /// not strategies of `r` are ignored; no candidate, no reference.
    pub fn set_reference(&mut self, r: &EvalResults, candidates: &[&str]) {
        let best = self
            .strategies
            .iter()
            .filter(|s| candidates.contains(&s.name.as_str()))
            .min_by(|a, b| a.mean.total_cmp(&b.mean))
            .map(|s| s.name.clone());
        let Some(best) = best else { return };
        let Some(refr) = r.strategies.iter().find(|s| s.name == best) else {
            return;
        };
        self.vs_reference = r
            .strategies
            .iter()
            .filter(|s| s.name != best)
            .map(|s| paired_difference(s, refr))
            .collect();
        self.reference = Some(best);
    }
}

/// A 1-D histogram with explicit edges and one count series per strategy.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Histogram1d {
    /// `bins + 1` edges.
    pub edges: Vec<f64>,
    /// `counts[strategy][bin]`.
    pub counts: Vec<Vec<u64>>,
    /// Per strategy: values below the first / above the last edge.
    pub underflow: Vec<u64>,
    pub overflow: Vec<u64>,
}

/// The joint range density of one strategy.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RangeDensity {
    pub strategy: String,
    pub hist: Histogram2d,
}

/// Every series the figures draw (`figures.json`), derived from the
/// results like the summary.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FigureData {
    pub strategies: Vec<String>,
    pub ts: f64,
    pub warmup: usize,
    pub cost_threshold: f64,
    /// One world-frame sample per strategy (same run index: same target path).
    pub samples: Vec<SampleRun>,
    /// Time-averaged cost per run (m^2), log-spaced bins over all strategies.
    pub mean_cost: Histogram1d,
    /// Per-step cost (m^2): the fine log histogram merged into wider bins.
    pub step_cost: Histogram1d,
    /// Separation angle (deg), [`GAMMA_BINS`] bins over [0, 180].
    pub separation: Histogram1d,
    pub ranges: Vec<RangeDensity>,
    pub transient: Vec<TransientStats>,
}

impl FigureData {
    pub fn new(r: &EvalResults) -> Self {
        let s = &r.strategies;
        FigureData {
            strategies: s.iter().map(|x| x.name.clone()).collect(),
            ts: r.plan.ts,
            warmup: r.plan.warmup,
            cost_threshold: r.plan.cost_threshold,
            samples: s.iter().map(|x| x.sample.clone()).collect(),
            mean_cost: mean_cost_histogram(s),
            step_cost: step_cost_histogram(s),
            separation: Histogram1d {
                edges: (0..=GAMMA_BINS)
                    .map(|k| 180.0 * k as f64 / GAMMA_BINS as f64)
                    .collect(),
                counts: s.iter().map(|x| x.gamma.clone()).collect(),
                underflow: vec![0; s.len()],
                overflow: vec![0; s.len()],
            },
            ranges: s
                .iter()
                .map(|x| RangeDensity {
                    strategy: x.name.clone(),
                    hist: x.ranges.clone(),
                })
                .collect(),
            transient: s.iter().map(|x| x.transient.clone()).collect(),
        }
    }
}

/// Log-spaced bins from the smallest to the largest run mean of any
/// strategy; every run is counted (the top edge belongs to the last bin).
fn mean_cost_histogram(s: &[StrategyResults]) -> Histogram1d {
    let all = || {
        s.iter()
            .flat_map(|x| x.runs.iter().map(|r| r.mean_cost))
            .filter(|c| c.is_finite() && *c > 0.0)
    };
    let lo = all().fold(f64::INFINITY, f64::min);
    let hi = all().fold(0.0f64, f64::max);
    let (lo, hi) = if lo.is_finite() && hi > lo {
        (lo, hi)
    } else if lo.is_finite() {
        (lo * 0.9, lo * 1.1)
    } else {
        (1.0, 10.0)
    };
    let w = crate::trig::ln(hi / lo) / MEAN_COST_BINS as f64;
    let mut edges: Vec<f64> = (0..=MEAN_COST_BINS)
        .map(|k| lo * crate::trig::exp(k as f64 * w))
        .collect();
    // Exact ends, so the extremes land inside.
    edges[0] = lo;
    edges[MEAN_COST_BINS] = hi;
    let mut counts = Vec::new();
    let mut overflow = Vec::new();
    for x in s {
        let mut c = vec![0u64; MEAN_COST_BINS];
        let mut bad = 0;
        for r in &x.runs {
            let v = r.mean_cost;
            if !(v.is_finite() && v > 0.0) {
                bad += 1;
                continue;
            }
            let k = ((crate::trig::ln(v / lo) / w).max(0.0) as usize).min(MEAN_COST_BINS - 1);
            c[k] += 1;
        }
        counts.push(c);
        overflow.push(bad);
    }
    Histogram1d {
        edges,
        counts,
        underflow: vec![0; s.len()],
        overflow,
    }
}

/// The fine per-step histograms merged into about
/// [`STEP_COST_DISPLAY_BINS`] bins spanning the occupied fine bins of all
/// strategies; coarse edges are fine edges, so counts are exact sums.
fn step_cost_histogram(s: &[StrategyResults]) -> Histogram1d {
    let Some(first) = s.first() else {
        return Histogram1d {
            edges: vec![COST_HIST_LO, COST_HIST_HI],
            counts: Vec::new(),
            underflow: Vec::new(),
            overflow: Vec::new(),
        };
    };
    let n = first.step_cost.counts.len();
    let occupied = |x: &StrategyResults| {
        let c = &x.step_cost.counts;
        (c.iter().position(|&v| v > 0), c.iter().rposition(|&v| v > 0))
    };
    let (mut lo, mut hi) = (n, 0);
    for x in s {
        if let (Some(a), Some(b)) = occupied(x) {
            lo = lo.min(a);
            hi = hi.max(b);
        }
    }
    if lo > hi {
        (lo, hi) = (0, n - 1);
    }
    let group = (hi - lo + 1).div_ceil(STEP_COST_DISPLAY_BINS).max(1);
    let bins = (hi - lo + 1).div_ceil(group);
    let edges = (0..=bins)
        .map(|k| first.step_cost.edge((lo + k * group).min(n)))
        .collect();
    let mut counts = Vec::new();
    let mut under = Vec::new();
    let mut over = Vec::new();
    for x in s {
        let h = &x.step_cost;
        let c: Vec<u64> = (0..bins)
            .map(|k| {
                h.counts[lo + k * group..(lo + (k + 1) * group).min(n)]
                    .iter()
                    .sum()
            })
            .collect();
        // Fine bins outside [lo, hi] are empty by construction.
        counts.push(c);
        under.push(h.underflow);
        over.push(h.overflow);
    }
    Histogram1d {
        edges,
        counts,
        underflow: under,
        overflow: over,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::closed_loop::{simulate_runs, GreedyStrategy, RandomStrategy};
    use crate::rng::{Purpose, Stream};
    use crate::standoff::StandoffStrategy;

    use crate::kernel::quick_test_kernel as setup;

    fn small_plan(cfg: &Config) -> EvalPlan {
        let mut p = EvalPlan::from_config(cfg);
        p.runs = 24;
        p.steps = 50;
        p.warmup = 10;
        p.transient_runs = 40;
        p.transient_steps = 12;
        p.sample_steps = 30;
        p.sample_run = 3;
        p.seed = 99;
        p
    }

    #[test]
    fn same_run_index_same_target_path_and_start() {
        let (cfg, k) = setup();
        let standoff = StandoffStrategy::new(&cfg);
        let random = RandomStrategy {
            rolls: k.uav.rolls.clone(),
            seed: 5,
        };
        let a = sample_run(&cfg, &k, &standoff, 7, 4, 60);
        let b = sample_run(&cfg, &k, &random, 7, 4, 60);
        assert_eq!(a.target, b.target, "common random numbers: the same target path");
        assert_eq!(a.uav[0][0], b.uav[0][0]);
        assert_eq!(a.uav[1][0], b.uav[1][0]);
        assert_ne!(a.uav[0], b.uav[0], "different strategies fly differently");
        let c = sample_run(&cfg, &k, &standoff, 7, 5, 60);
        assert_ne!(a.target, c.target, "another run index is another path");
    }

    #[test]
    fn runs_match_simulate_runs_and_the_sample_run() {
        let (cfg, k) = setup();
        let standoff = StandoffStrategy::new(&cfg);
        let random = RandomStrategy {
            rolls: k.uav.rolls.clone(),
            seed: 5,
        };
        let plan = small_plan(&cfg);
        let strategies: [&dyn Strategy; 2] = [&standoff, &random];
        let r = evaluate(&cfg, &k, &strategies, &plan, &|_| {}).unwrap();
        let init = |_: u64, rng: &mut Stream| initial_condition(&cfg, &k.uav.rolls, rng);
        for (s, res) in strategies.iter().zip(&r.strategies) {
            let want = simulate_runs(&k, *s, plan.seed, plan.runs, plan.steps, plan.warmup, &init);
            for (a, b) in res.runs.iter().zip(&want) {
                assert_eq!(a.mean_cost.to_bits(), b.mean_cost.to_bits());
            }
            let alone = sample_run(&cfg, &k, *s, plan.seed, plan.sample_run, plan.sample_steps);
            assert_eq!(res.sample, alone);
            assert_eq!(res.sample.len(), plan.sample_steps + 1);
        }
        assert_eq!(r.strategies[0].sample.target, r.strategies[1].sample.target);
    }

    #[test]
    fn summary_recomputes_from_raw_steps() {
        let (cfg, k) = setup();
        let standoff = StandoffStrategy::new(&cfg);
        let greedy = GreedyStrategy {
            kernel: &k,
            samples: 4,
            seed: 1,
        };
        let mut plan = small_plan(&cfg);
        plan.keep_steps = true;
        plan.cost_threshold = 150.0;
        let strategies: [&dyn Strategy; 2] = [&standoff, &greedy];
        let r = evaluate(&cfg, &k, &strategies, &plan, &|_| {}).unwrap();
        let s = Summary::new(&r);
        for (res, sum) in r.strategies.iter().zip(&s.strategies) {
            let steps = res.steps.as_ref().unwrap();
            assert_eq!(steps.len(), plan.runs);
            let means: Vec<f64> = steps
                .iter()
                .map(|v| v.iter().map(|x| x.cost).sum::<f64>() / v.len() as f64)
                .collect();
            let m = means.iter().sum::<f64>() / means.len() as f64;
            let sd = (means.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (means.len() - 1) as f64).sqrt();
            assert!((m - sum.mean).abs() < 1e-9 * m, "{m} vs {}", sum.mean);
            assert!((sd - sum.std).abs() < 1e-9 * sd);
            let mut all: Vec<f64> = steps.iter().flatten().map(|x| x.cost).collect();
            all.sort_by(f64::total_cmp);
            let n = all.len();
            assert_eq!(n, plan.runs * plan.steady_steps());
            for (p, got) in [(0.98, sum.p98_step), (0.5, sum.p50_step)] {
                let exact = all[nearest_rank(n, p) - 1];
                assert!(
                    (got / exact - 1.0).abs() <= COST_BIN_WIDTH,
                    "p{p}: histogram {got} vs exact {exact}"
                );
            }
            let over = all.iter().filter(|c| **c > plan.cost_threshold).count();
            assert!((sum.over_threshold_freq - over as f64 / n as f64).abs() < 1e-12);
            let g = steps.iter().flatten().map(|x| x.gamma).sum::<f64>() / n as f64;
            assert!((g.to_degrees() - sum.mean_gamma_deg).abs() < 1e-9);
            let rho1 = steps.iter().flatten().map(|x| x.rho[0]).sum::<f64>() / n as f64;
            assert!((rho1 - sum.mean_rho1).abs() < 1e-9);
        }
        // Paired difference on run index.
        let d: Vec<f64> = r.strategies[0]
            .runs
            .iter()
            .zip(&r.strategies[1].runs)
            .map(|(a, b)| a.mean_cost - b.mean_cost)
            .collect();
        let dm = d.iter().sum::<f64>() / d.len() as f64;
        assert!((dm - s.paired[0].mean).abs() < 1e-9);
        assert_eq!(s.paired[0].baseline, "greedy");

        // Transient: mean and p98 per time from the raw costs.
        for res in &r.strategies {
            let rows = res.transient_costs.as_ref().unwrap();
            let t = &res.transient;
            assert_eq!(t.time.len(), plan.transient_steps + 1);
            for k in 0..plan.transient_steps {
                let mut col: Vec<f64> = rows.iter().map(|r| r[k]).collect();
                let m = col.iter().sum::<f64>() / col.len() as f64;
                col.sort_by(f64::total_cmp);
                let p98 = col[nearest_rank(col.len(), 0.98) - 1];
                assert!((t.mean[k + 1] - m).abs() < 1e-9 * m);
                assert_eq!(t.p98[k + 1], p98);
                assert!(t.p98_lo[k + 1] <= p98 && p98 <= t.p98_hi[k + 1]);
                assert!(t.mean_lo[k + 1] < m && m < t.mean_hi[k + 1]);
            }
        }

        // Figure data: every run and every steady step counted once.
        let fd = FigureData::new(&r);
        for (i, res) in r.strategies.iter().enumerate() {
            let steady = (plan.runs * plan.steady_steps()) as u64;
            let sum: u64 = fd.mean_cost.counts[i].iter().sum::<u64>() + fd.mean_cost.overflow[i];
            assert_eq!(sum, plan.runs as u64);
            let sum: u64 = fd.step_cost.counts[i].iter().sum::<u64>()
                + fd.step_cost.underflow[i]
                + fd.step_cost.overflow[i];
            assert_eq!(sum, steady);
            assert_eq!(fd.separation.counts[i].iter().sum::<u64>(), steady);
            assert_eq!(fd.ranges[i].hist.total(), steady);
            assert_eq!(fd.samples[i], res.sample);
        }
    }

    #[test]
    fn results_do_not_depend_on_the_thread_count() {
        let (cfg, k) = setup();
        let standoff = StandoffStrategy::new(&cfg);
        let plan = small_plan(&cfg);
        let strategies: [&dyn Strategy; 1] = [&standoff];
        let run = |n| {
            rayon::ThreadPoolBuilder::new()
                .num_threads(n)
                .build()
                .unwrap()
                .install(|| evaluate(&cfg, &k, &strategies, &plan, &|_| {}).unwrap())
        };
        assert_eq!(run(1), run(3));
    }

    #[test]
    fn the_reference_is_the_best_candidate_and_pairs_recompute() {
        let (cfg, k) = setup();
        let plan = small_plan(&cfg);
        let standoff = StandoffStrategy::new(&cfg);
        let random = RandomStrategy {
            rolls: k.uav.rolls.clone(),
            seed: 5,
        };
        let greedy = GreedyStrategy {
            kernel: &k,
            samples: 2,
            seed: 1,
        };
        let r = evaluate(&cfg, &k, &[&greedy, &standoff, &random], &plan, &|_| {}).unwrap();
        let mut s = Summary::new(&r);
        s.set_reference(&r, &["nothing"]);
        assert_eq!(s.reference, None);
        assert!(s.vs_reference.is_empty());
        s.set_reference(&r, &["standoff", "random"]);
        let mean = |n: &str| s.strategies.iter().find(|x| x.name == n).unwrap().mean;
        let best = if mean("standoff") <= mean("random") {
            "standoff"
        } else {
            "random"
        };
        assert_eq!(s.reference.as_deref(), Some(best));
        assert_eq!(s.vs_reference.len(), 2);
        for d in &s.vs_reference {
            assert_eq!(d.baseline, best);
            assert_ne!(d.reference, best);
            // The mean paired difference is the difference of the means.
            assert!((d.mean - (mean(&d.reference) - mean(best))).abs() < 1e-9);
        }
    }

    #[test]
    fn bad_plans_and_lists_are_refused() {
        let (cfg, k) = setup();
        let standoff = StandoffStrategy::new(&cfg);
        let mut plan = small_plan(&cfg);
        plan.runs = 0;
        let e = evaluate(&cfg, &k, &[&standoff], &plan, &|_| {}).unwrap_err();
        assert!(matches!(e, EvalError::Invalid { field: "runs", .. }), "{e}");
        let plan = small_plan(&cfg);
        assert_eq!(
            evaluate(&cfg, &k, &[], &plan, &|_| {}).unwrap_err(),
            EvalError::NoStrategies
        );
        let e = evaluate(&cfg, &k, &[&standoff, &standoff], &plan, &|_| {}).unwrap_err();
        assert_eq!(e, EvalError::DuplicateName("standoff".into()));
    }

    #[test]
    fn log_histogram_quantiles_within_a_bin() {
        let mut h = LogHistogram::new(COST_HIST_LO, COST_HIST_HI, COST_BIN_WIDTH);
        let mut rng = Stream::new(2, Purpose::Test, &[]);
        let mut v: Vec<f64> = (0..20_000)
            .map(|_| 20.0 * crate::trig::exp(2.0 * rng.uniform()))
            .collect();
        v.push(0.01);
        v.push(1e9);
        for &x in &v {
            h.add(x);
        }
        assert_eq!((h.underflow, h.overflow, h.total()), (1, 1, v.len() as u64));
        v.sort_by(f64::total_cmp);
        for p in [0.1, 0.5, 0.98] {
            let exact = v[nearest_rank(v.len(), p) - 1];
            assert!(
                (h.quantile(p) / exact - 1.0).abs() < 0.5 * COST_BIN_WIDTH + 1e-12,
                "p{p}"
            );
        }
        assert_eq!(h.quantile(0.0), COST_HIST_LO);
        assert_eq!(h.quantile(1.0), f64::INFINITY);
    }

    #[test]
    fn order_statistic_interval_covers_95_percent() {
        let (l, u) = quantile_ci_ranks(2000, 0.98);
        // Normal approximation: 1960 -+ 1.96 sqrt(2000 * 0.98 * 0.02) = 1960 -+ 12.3.
        assert!(
            (1945..1950).contains(&l) && (1971..1976).contains(&u),
            "({l}, {u})"
        );
        // Monte Carlo coverage of the true 98th percentile of U(0, 1).
        let mut rng = Stream::new(3, Purpose::Test, &[]);
        let (n, trials) = (300, 2000);
        let (l, u) = quantile_ci_ranks(n, 0.98);
        let mut hit = 0;
        for _ in 0..trials {
            let mut x: Vec<f64> = (0..n).map(|_| rng.uniform()).collect();
            x.sort_by(f64::total_cmp);
            if x[l - 1] <= 0.98 && 0.98 < x[u - 1] {
                hit += 1;
            }
        }
        let cover = hit as f64 / trials as f64;
        assert!(cover > 0.93, "coverage {cover}");
        assert_eq!(quantile_ci_ranks(1, 0.98), (1, 1));
    }
}
