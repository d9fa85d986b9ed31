//! What a job reports: its phase, and one look at its progress for
//! `tandem status` (through the service) and the progress display.

use super::driver::Job;
use crate::lease::Counts;
use std::time::{Duration, Instant};
use tandem::store::JobKind;

#[derive(Debug, Clone, PartialEq)]
pub enum Phase {
    Starting,
    Running,
    Complete { digest: String },
    Failed { error: String },
}

/// One look at the job, for `tandem status` (through the service) and the
/// progress display.
#[derive(Debug, Clone, PartialEq)]
pub struct JobStatus {
    pub job: String,
    pub kind: JobKind,
    /// "starting", "waiting for workers", "running", "complete", "failed".
    pub state: &'static str,
    pub phase: Phase,
    pub horizon: usize,
    /// The step in progress (meaningless once complete).
    pub step: usize,
    pub steps_done: usize,
    pub step_tasks: u64,
    pub tasks_done: u64,
    pub tasks_leased: u64,
    pub tasks_pending: u64,
    pub workers: Vec<WorkerStatus>,
    pub transitions_per_s: f64,
    /// Seconds to the end at the current rate, when known.
    pub eta_s: Option<f64>,
    pub retries: u64,
    /// How long the running step has had no live worker.
    pub no_workers: Option<Duration>,
}

#[derive(Debug, Clone, PartialEq)]
pub struct WorkerStatus {
    pub id: u64,
    pub name: String,
    pub threads: u32,
    pub leases: usize,
    pub tasks_done: u64,
    pub last_seen: Duration,
}

impl Job {
    pub fn status(&self) -> JobStatus {
        let mut st = self.lock();
        let now = Instant::now();
        let done = st.transitions_done;
        st.rate.push_back((now, done));
        while st.rate.len() > 2 && now.duration_since(st.rate[0].0) > Duration::from_secs(30) {
            st.rate.pop_front();
        }
        let (t0, d0) = st.rate[0];
        let dt = now.duration_since(t0).as_secs_f64();
        let tps = if dt > 0.5 { (done - d0) as f64 / dt } else { 0.0 };
        let remaining = self.transitions_total().saturating_sub(done) as f64;
        let eta_s = if tps > 0.0 { remaining / tps } else { -1.0 };
        let Counts {
            total,
            done: tdone,
            leased,
            pending,
        } = st.table.counts();
        let workers = st
            .table
            .workers()
            .into_iter()
            .map(|(id, w, leases)| WorkerStatus {
                id,
                name: w.name.clone(),
                threads: w.threads,
                leases,
                tasks_done: w.tasks_done,
                last_seen: now.saturating_duration_since(w.last_seen),
            })
            .collect::<Vec<_>>();
        let no_workers = match (&st.phase, st.no_workers_since) {
            (Phase::Running, Some(t)) if workers.is_empty() => Some(now.saturating_duration_since(t)),
            _ => None,
        };
        let state = match &st.phase {
            Phase::Starting => "starting",
            Phase::Running if workers.is_empty() => "waiting for workers",
            Phase::Running => "running",
            Phase::Complete { .. } => "complete",
            Phase::Failed { .. } => "failed",
        };
        JobStatus {
            job: self.name.clone(),
            kind: self.context.kind(),
            state,
            phase: st.phase.clone(),
            horizon: self.context.horizon(),
            step: st.table.step().unwrap_or(0),
            steps_done: st.steps_done,
            step_tasks: total,
            tasks_done: tdone,
            tasks_leased: leased,
            tasks_pending: pending,
            workers,
            transitions_per_s: tps,
            eta_s: (eta_s >= 0.0).then_some(eta_s),
            retries: st.table.retries(),
            no_workers,
        }
    }

    pub fn transitions(&self) -> (u64, u64) {
        (self.lock().transitions_done, self.transitions_total())
    }

    /// Work of the whole job: transitions (coordinated) or grid lookups.
    fn transitions_total(&self) -> u64 {
        self.step_work.iter().sum()
    }

    /// Work (transitions, or grid lookups) of each step, indexed by `k`:
    /// steps run from `K - 1` down to 0, so after `n` committed steps the
    /// ones left are `k < K - n`.
    pub fn step_work(&self) -> &[u64] {
        &self.step_work
    }
}
