//! The summary: per-strategy statistics and paired differences, against
//! each other and the decoupled reference.

use super::{evaluate::*, plan::*, runs::*};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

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
    /// Share of steady states outside the strategy's domain (where a
    /// fitted policy clamps), and per coordinate; 0 for strategies that
    /// have none. Absent in summaries written before 2026-12-24.
    #[serde(default)]
    pub outside_domain: f64,
    #[serde(default)]
    pub outside_domain_by_field: BTreeMap<String, f64>,
}

/// Above this share of steady states outside its domain a strategy's
/// evaluation warns: its decisions there are extrapolations.
pub const OUTSIDE_DOMAIN_WARN: f64 = 0.01;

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
pub(super) fn paired_difference(a: &StrategyResults, b: &StrategyResults) -> PairedDifference {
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

pub(super) fn mean_std(x: impl Iterator<Item = f64> + Clone) -> (f64, f64, usize) {
    let n = x.clone().count();
    let m = x.clone().sum::<f64>() / n.max(1) as f64;
    let v = x.map(|y| (y - m).powi(2)).sum::<f64>() / (n as f64 - 1.0).max(1.0);
    (m, v.sqrt(), n)
}

impl StrategySummary {
    /// The warning an evaluation prints for this strategy, if its states
    /// left its domain more often than [`OUTSIDE_DOMAIN_WARN`].
    pub fn domain_warning(&self) -> Option<String> {
        let fields = self.outside_domain_by_field.iter().map(|(k, f)| (k.as_str(), *f));
        domain_warning(&self.name, self.outside_domain, fields)
    }
}

/// The warning for a strategy `name` whose states left its domain in a
/// `share` of states (per coordinate: `fields`), if above
/// [`OUTSIDE_DOMAIN_WARN`] (`tandem eval` and `tandem simulate` print it).
pub fn domain_warning<'a>(
    name: &str,
    share: f64,
    fields: impl Iterator<Item = (&'a str, f64)>,
) -> Option<String> {
    (share > OUTSIDE_DOMAIN_WARN).then(|| {
        let fields: Vec<String> = fields
            .filter(|(_, f)| *f > 0.0)
            .map(|(k, f)| format!("{k} {:.1}%", 100.0 * f))
            .collect();
        format!(
            "{name}: {:.1}% of states are outside its domain ({}), where it clamps: its decisions there extrapolate the fit; a wider domain (mesh.rho_mean, mesh.rho_std; docs/aircraft.md) may fly better",
            100.0 * share,
            fields.join(", ")
        )
    })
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
                    outside_domain: s.outside.share(),
                    outside_domain_by_field: s
                        .outside
                        .field_shares()
                        .into_iter()
                        .filter(|(_, f)| *f > 0.0)
                        .map(|(k, f)| (k.to_string(), f))
                        .collect(),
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
