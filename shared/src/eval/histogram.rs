//! Fixed-bin histograms every run adds into (O(1) memory a run).

use serde::{Deserialize, Serialize};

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
        let n = (crate::num::trig::ln(hi / lo) / width).ceil() as usize;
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
        self.lo * crate::num::trig::exp(k as f64 * self.width)
    }

    pub fn add(&mut self, x: f64) {
        if !x.is_finite() {
            self.overflow += 1;
        } else if x < self.lo {
            self.underflow += 1;
        } else {
            let k = (crate::num::trig::ln(x / self.lo) / self.width) as usize;
            match self.counts.get_mut(k) {
                Some(c) => *c += 1,
                None => self.overflow += 1,
            }
        }
    }

    pub(super) fn merge(&mut self, o: &LogHistogram) {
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
                return self.lo * crate::num::trig::exp((k as f64 + 0.5) * self.width);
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
    pub(super) fn new(max: f64, bins: usize) -> Self {
        Histogram2d {
            max,
            bins,
            counts: vec![0; bins * bins],
            outside: 0,
        }
    }

    pub(super) fn add(&mut self, a: f64, b: f64) {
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

    pub(super) fn merge(&mut self, o: &Histogram2d) {
        for (a, b) in self.counts.iter_mut().zip(&o.counts) {
            *a += b;
        }
        self.outside += o.outside;
    }

    pub fn total(&self) -> u64 {
        self.outside + self.counts.iter().sum::<u64>()
    }
}
