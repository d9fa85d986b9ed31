//! Running the protocol: steady-state and transient runs of every
//! strategy on common random numbers, accumulated per strategy.

use super::{histogram::*, plan::*, protocol::*, runs::*};
use crate::model::config::Config;
use crate::model::gec::CostKind;
use crate::model::kernel::TransitionKernel;
use crate::model::state::State;
use crate::strategy::closed_loop::{run_closed_loop, run_stream};
use crate::strategy::Strategy;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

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
    /// Steady states outside the strategy's domain.
    pub outside: DomainExits,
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
pub(super) struct Acc {
    runs: Vec<RunStats>,
    steps: Vec<(u64, Vec<StepRecord>)>,
    step_cost: LogHistogram,
    gamma: Vec<u64>,
    ranges: Histogram2d,
    outside: DomainExits,
    sample: Option<SampleRun>,
}

impl Acc {
    pub(super) fn new(plan: &EvalPlan) -> Self {
        Acc {
            runs: Vec::new(),
            steps: Vec::new(),
            step_cost: LogHistogram::new(COST_HIST_LO, COST_HIST_HI, COST_BIN_WIDTH),
            gamma: vec![0; GAMMA_BINS],
            ranges: Histogram2d::new(plan.range_max, RANGE_BINS),
            outside: DomainExits::default(),
            sample: None,
        }
    }

    pub(super) fn merge(mut self, mut o: Acc) -> Acc {
        self.runs.append(&mut o.runs);
        self.steps.append(&mut o.steps);
        self.step_cost.merge(&o.step_cost);
        for (a, b) in self.gamma.iter_mut().zip(&o.gamma) {
            *a += b;
        }
        self.ranges.merge(&o.ranges);
        self.outside.merge(&o.outside);
        self.sample = self.sample.or(o.sample);
        self
    }
}

/// Separation-angle bin of `gamma` (rad, in [0, pi]).
pub fn gamma_bin(gamma: f64) -> usize {
    let f = gamma / std::f64::consts::PI * GAMMA_BINS as f64;
    (f.max(0.0) as usize).min(GAMMA_BINS - 1)
}

pub(super) fn steady_run(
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
                // As `sample_run` counts them, so the record is the same.
                sample.outside.add(strategy.outside_domain(v.state));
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
            acc.outside.add(strategy.outside_domain(v.state));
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
    let lp = crate::num::trig::ln(p);
    let lq = crate::num::trig::ln(1.0 - p);
    let ln_n1 = libm::lgamma(nf + 1.0);
    let mut cdf = Vec::with_capacity(n + 1);
    let mut acc = 0.0;
    for k in 0..=n {
        let kf = k as f64;
        let lpmf = ln_n1 - libm::lgamma(kf + 1.0) - libm::lgamma(nf - kf + 1.0) + kf * lp + (nf - kf) * lq;
        acc += crate::num::trig::exp(lpmf);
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
pub(super) fn column_stats(col: &mut [f64], ranks: (usize, usize)) -> [f64; 6] {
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

pub(super) fn transient(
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
            outside,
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
            outside,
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
