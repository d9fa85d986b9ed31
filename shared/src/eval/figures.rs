//! Figure data, derived from the results alone.

use super::{evaluate::*, histogram::*, protocol::*, runs::*};
use serde::{Deserialize, Serialize};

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
pub(super) fn mean_cost_histogram(s: &[StrategyResults]) -> Histogram1d {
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
    let w = crate::num::trig::ln(hi / lo) / MEAN_COST_BINS as f64;
    let mut edges: Vec<f64> = (0..=MEAN_COST_BINS)
        .map(|k| lo * crate::num::trig::exp(k as f64 * w))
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
            let k = ((crate::num::trig::ln(v / lo) / w).max(0.0) as usize).min(MEAN_COST_BINS - 1);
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
pub(super) fn step_cost_histogram(s: &[StrategyResults]) -> Histogram1d {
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
