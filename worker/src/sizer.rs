//! How many tasks a lease asks for.

use std::time::Duration;

/// How many tasks to ask for: enough for about [`LeaseSizer::TARGET`] of
/// work a lease, so the per-lease cost (two RPCs, a hand-off to the pool,
/// validation) stays around 1% however long a task is, while a step's last
/// lease still ends soon after the others. `--max-tasks` fixes the size.
pub(crate) struct LeaseSizer {
    fixed: Option<u32>,
    threads: u32,
    /// Smoothed seconds of wall time per task on this worker.
    per_task: Option<f64>,
}

impl LeaseSizer {
    const TARGET: Duration = Duration::from_millis(150);

    pub(crate) fn new(fixed: Option<u32>, threads: usize) -> Self {
        LeaseSizer {
            fixed,
            threads: threads.max(1) as u32,
            per_task: None,
        }
    }

    pub(crate) fn observe(&mut self, tasks: usize, wall: Duration) {
        if tasks == 0 {
            return;
        }
        let x = wall.as_secs_f64() / tasks as f64;
        self.per_task = Some(self.per_task.map_or(x, |p| 0.7 * p + 0.3 * x));
    }

    pub(crate) fn tasks(&self) -> u32 {
        if let Some(n) = self.fixed {
            return n.max(1);
        }
        let (lo, hi) = (self.threads, 64 * self.threads);
        match self.per_task {
            None => 4 * self.threads,
            Some(p) => ((Self::TARGET.as_secs_f64() / p.max(1e-6)).round() as u32).clamp(lo, hi),
        }
    }
}
