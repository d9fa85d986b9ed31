//! The lease table: which task of the step in progress is pending, leased
//! to which worker under which attempt, or done. Pure bookkeeping with an
//! explicit clock (`now` is an argument), so every rule below is unit
//! tested without RPCs or sleeps.
//!
//! Rules:
//! - A task is the unit of retry. A lease batches tasks; each leased task
//!   carries an attempt number, and a result counts only if it names a lease
//!   the worker holds and the task's current attempt under that lease.
//!   Everything else (late, duplicate, after expiry) is ignored.
//! - A lease lives `lease_ttl` past the last heartbeat of its worker, and
//!   never longer than `lease_max` in all (a worker that heartbeats but
//!   never finishes is hung). A worker silent for `worker_timeout` is lost,
//!   with all its leases.
//! - A task that goes back to pending gets a new attempt number, so a late
//!   result of the old attempt can never be confused with the new one.
//! - Retries are bounded: `max_attempts` leases per task (worker lost,
//!   expiry, retryable error), `max_deterministic` deterministic failures.
//!   Past either bound the job fails; finished tasks are kept.
//!
//! The table is generic over the task key and its result, so the
//! coordinated policy (cells, `CellFit`) and the uncoordinated baseline
//! (grid chunks, `ChunkResult`) share every rule above.

use std::collections::{BTreeMap, HashMap, VecDeque};
use std::fmt::Debug;
use std::hash::Hash;
use std::time::{Duration, Instant};

/// What a task key must be: small, ordered (canonical lease order) and printable.
pub trait Key: Copy + Ord + Hash + Debug {}
impl<T: Copy + Ord + Hash + Debug> Key for T {}

#[derive(Debug, Clone)]
pub struct LeaseConfig {
    /// Most tasks handed out in one lease.
    pub max_tasks_per_lease: usize,
    pub lease_ttl: Duration,
    pub lease_max: Duration,
    pub worker_timeout: Duration,
    pub max_attempts: u32,
    pub max_deterministic: u32,
}

impl Default for LeaseConfig {
    fn default() -> Self {
        LeaseConfig {
            max_tasks_per_lease: 64,
            lease_ttl: Duration::from_secs(30),
            lease_max: Duration::from_secs(1800),
            worker_timeout: Duration::from_secs(15),
            max_attempts: 10,
            max_deterministic: 3,
        }
    }
}

/// How a task failed, as the worker classified it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FailureKind {
    Retryable,
    Deterministic,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum TaskState {
    Pending { attempt: u32 },
    Leased { lease: u64, attempt: u32 },
    Done,
}

#[derive(Debug, Clone)]
struct LeaseEntry<K> {
    worker: u64,
    /// Tasks of the lease still outstanding, with their attempts.
    tasks: BTreeMap<K, u32>,
    expires: Instant,
    hard_deadline: Instant,
}

#[derive(Debug, Clone)]
pub struct WorkerEntry {
    pub name: String,
    pub threads: u32,
    pub last_seen: Instant,
    pub tasks_done: u64,
}

/// A granted lease.
#[derive(Debug, Clone, PartialEq)]
pub struct Grant<K> {
    pub lease_id: u64,
    pub k: usize,
    pub tasks: Vec<(K, u32)>,
}

#[derive(Debug, Clone, PartialEq)]
pub enum LeaseOutcome<K> {
    Granted(Grant<K>),
    /// Nothing leasable now (all leased, or between steps).
    Wait,
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum TableError {
    #[error("unknown worker {0} (lost or never registered): register again")]
    UnknownWorker(u64),
    #[error("lease {lease} is held by another worker, not by worker {worker}")]
    NotYourLease { lease: u64, worker: u64 },
}

/// What a submission did.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct SubmitOutcome {
    pub accepted: u32,
    pub ignored: u32,
}

/// Counts for status reports.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Counts {
    pub total: u64,
    pub done: u64,
    pub leased: u64,
    pub pending: u64,
}

/// Tasks of type `K` with results of type `R` (cloned only for checkpoints:
/// make a large result an `Arc`).
pub struct LeaseTable<K, R> {
    cfg: LeaseConfig,
    k: Option<usize>,
    tasks: BTreeMap<K, TaskState>,
    /// Pending tasks in the order they are handed out (canonical order
    /// first, retries after).
    queue: VecDeque<K>,
    leases: HashMap<u64, LeaseEntry<K>>,
    workers: BTreeMap<u64, WorkerEntry>,
    next_lease: u64,
    next_worker: u64,
    fits: BTreeMap<K, R>,
    /// Done since the last checkpoint.
    unsaved: Vec<K>,
    attempts: HashMap<K, u32>,
    deterministic: HashMap<K, u32>,
    retries: u64,
    failure: Option<String>,
}

impl<K: Key, R: Clone> LeaseTable<K, R> {
    pub fn new(cfg: LeaseConfig) -> Self {
        LeaseTable {
            cfg,
            k: None,
            tasks: BTreeMap::new(),
            queue: VecDeque::new(),
            leases: HashMap::new(),
            workers: BTreeMap::new(),
            next_lease: 1,
            next_worker: 1,
            fits: BTreeMap::new(),
            unsaved: Vec::new(),
            attempts: HashMap::new(),
            deterministic: HashMap::new(),
            retries: 0,
            failure: None,
        }
    }

    pub fn config(&self) -> &LeaseConfig {
        &self.cfg
    }

    /// Starts step `k` with its tasks; `done` are fits recovered from a
    /// checkpoint (already saved). Leases of an earlier step are dropped.
    pub fn start_step(&mut self, k: usize, tasks: &[K], done: BTreeMap<K, R>) {
        self.k = Some(k);
        self.leases.clear();
        self.tasks = tasks
            .iter()
            .map(|&t| {
                let st = if done.contains_key(&t) {
                    TaskState::Done
                } else {
                    TaskState::Pending { attempt: 1 }
                };
                (t, st)
            })
            .collect();
        self.queue = tasks.iter().copied().filter(|t| !done.contains_key(t)).collect();
        self.fits = done;
        self.unsaved.clear();
        self.attempts = self.queue.iter().map(|&t| (t, 1)).collect();
        self.deterministic.clear();
    }

    /// No step in progress (between steps, or the job is over).
    pub fn idle(&mut self) {
        self.k = None;
        self.leases.clear();
        self.queue.clear();
    }

    pub fn step(&self) -> Option<usize> {
        self.k
    }

    pub fn register(&mut self, name: &str, threads: u32, now: Instant) -> u64 {
        let id = self.next_worker;
        self.next_worker += 1;
        self.workers.insert(
            id,
            WorkerEntry {
                name: name.to_string(),
                threads,
                last_seen: now,
                tasks_done: 0,
            },
        );
        id
    }

    pub fn has_workers(&self) -> bool {
        !self.workers.is_empty()
    }

    pub fn workers(&self) -> impl Iterator<Item = (u64, &WorkerEntry, usize)> {
        self.workers.iter().map(|(&id, w)| {
            let leases = self.leases.values().filter(|l| l.worker == id).count();
            (id, w, leases)
        })
    }

    fn touch(&mut self, worker: u64, now: Instant) -> Result<(), TableError> {
        match self.workers.get_mut(&worker) {
            Some(w) => {
                w.last_seen = now;
                Ok(())
            }
            None => Err(TableError::UnknownWorker(worker)),
        }
    }

    /// Up to `max` pending tasks of the current step for `worker`.
    pub fn lease(&mut self, worker: u64, max: usize, now: Instant) -> Result<LeaseOutcome<K>, TableError> {
        self.touch(worker, now)?;
        let Some(k) = self.k else {
            return Ok(LeaseOutcome::Wait);
        };
        if self.failure.is_some() {
            return Ok(LeaseOutcome::Wait);
        }
        // Guided self-scheduling: no lease takes more than an even share
        // of what is left among the registered threads, so leases shrink
        // toward the end of a step and the workers finish it together
        // instead of one idling through the other's last full lease.
        let threads = self
            .workers
            .values()
            .map(|w| w.threads.max(1) as usize)
            .sum::<usize>();
        let share = self.queue.len().div_ceil(threads.max(1)).max(1);
        let n = max.clamp(1, self.cfg.max_tasks_per_lease.max(1)).min(share);
        let id = self.next_lease;
        let mut granted = BTreeMap::new();
        while granted.len() < n {
            let Some(t) = self.queue.pop_front() else { break };
            if let Some(TaskState::Pending { attempt }) = self.tasks.get(&t).copied() {
                self.tasks.insert(t, TaskState::Leased { lease: id, attempt });
                granted.insert(t, attempt);
            }
        }
        if granted.is_empty() {
            return Ok(LeaseOutcome::Wait);
        }
        self.next_lease += 1;
        let tasks: Vec<(K, u32)> = granted.iter().map(|(&t, &a)| (t, a)).collect();
        self.leases.insert(
            id,
            LeaseEntry {
                worker,
                tasks: granted,
                expires: now + self.cfg.lease_ttl,
                hard_deadline: now + self.cfg.lease_max,
            },
        );
        Ok(LeaseOutcome::Granted(Grant {
            lease_id: id,
            k,
            tasks,
        }))
    }

    /// Extends the worker's leases; returns the ids it named but no longer holds.
    pub fn heartbeat(&mut self, worker: u64, leases: &[u64], now: Instant) -> Result<Vec<u64>, TableError> {
        self.touch(worker, now)?;
        let ttl = self.cfg.lease_ttl;
        for l in self.leases.values_mut().filter(|l| l.worker == worker) {
            l.expires = (now + ttl).min(l.hard_deadline);
        }
        Ok(leases
            .iter()
            .copied()
            .filter(|id| self.leases.get(id).is_none_or(|l| l.worker != worker))
            .collect())
    }

    /// Puts a leased task back (new attempt), counting the retry.
    fn requeue(&mut self, t: K, why: &str) {
        let a = self.attempts.entry(t).or_insert(1);
        *a += 1;
        let attempt = *a;
        self.retries += 1;
        if attempt > self.cfg.max_attempts && self.failure.is_none() {
            self.failure = Some(format!(
                "task {t:?} was attempted {} times without a result (last: {why})",
                attempt - 1
            ));
        }
        self.tasks.insert(t, TaskState::Pending { attempt });
        self.queue.push_back(t);
    }

    fn drop_lease(&mut self, id: u64, why: &str) {
        if let Some(l) = self.leases.remove(&id) {
            for (t, attempt) in l.tasks {
                if self.tasks.get(&t) == Some(&TaskState::Leased { lease: id, attempt }) {
                    self.requeue(t, why);
                }
            }
        }
    }

    /// Loses silent workers and expired leases; returns how many leases expired.
    pub fn expire(&mut self, now: Instant) -> usize {
        let timeout = self.cfg.worker_timeout;
        let lost: Vec<u64> = self
            .workers
            .iter()
            .filter(|(_, w)| now.saturating_duration_since(w.last_seen) > timeout)
            .map(|(&id, _)| id)
            .collect();
        for w in &lost {
            self.workers.remove(w);
        }
        let expired: Vec<(u64, &'static str)> = self
            .leases
            .iter()
            .filter_map(|(&id, l)| {
                if lost.contains(&l.worker) {
                    Some((id, "worker lost"))
                } else if now >= l.hard_deadline {
                    Some((id, "lease ran past its maximum duration"))
                } else if now >= l.expires {
                    Some((id, "lease expired"))
                } else {
                    None
                }
            })
            .collect();
        for &(id, why) in &expired {
            self.drop_lease(id, why);
        }
        expired.len()
    }

    /// A worker hands back its lease (shutdown) or sent a malformed result.
    pub fn release(&mut self, worker: u64, lease: u64, now: Instant) -> Result<(), TableError> {
        self.touch(worker, now)?;
        match self.leases.get(&lease) {
            Some(l) if l.worker != worker => Err(TableError::NotYourLease { lease, worker }),
            Some(_) => {
                self.drop_lease(lease, "handed back");
                Ok(())
            }
            None => Ok(()),
        }
    }

    /// Checks that `worker` may submit for `lease` (unknown leases are stale, fine).
    pub fn check_holder(&self, worker: u64, lease: u64) -> Result<(), TableError> {
        if !self.workers.contains_key(&worker) {
            return Err(TableError::UnknownWorker(worker));
        }
        match self.leases.get(&lease) {
            Some(l) if l.worker != worker => Err(TableError::NotYourLease { lease, worker }),
            _ => Ok(()),
        }
    }

    /// Whether `(t, attempt)` is outstanding under `lease`.
    fn current(&self, lease: u64, t: K, attempt: u32) -> bool {
        self.tasks.get(&t) == Some(&TaskState::Leased { lease, attempt })
    }

    fn finish_in_lease(&mut self, lease: u64, t: K) {
        if let Some(l) = self.leases.get_mut(&lease) {
            l.tasks.remove(&t);
            if l.tasks.is_empty() {
                self.leases.remove(&lease);
            }
        }
    }

    /// Records validated results and failures of one lease.
    pub fn submit(
        &mut self,
        worker: u64,
        lease: u64,
        fits: Vec<(K, u32, R)>,
        failures: Vec<(K, u32, FailureKind, String)>,
        now: Instant,
    ) -> Result<SubmitOutcome, TableError> {
        self.check_holder(worker, lease)?;
        self.touch(worker, now)?;
        let mut out = SubmitOutcome::default();
        for (t, attempt, fit) in fits {
            if !self.current(lease, t, attempt) {
                out.ignored += 1;
                continue;
            }
            self.tasks.insert(t, TaskState::Done);
            self.fits.insert(t, fit);
            self.unsaved.push(t);
            self.finish_in_lease(lease, t);
            if let Some(w) = self.workers.get_mut(&worker) {
                w.tasks_done += 1;
            }
            out.accepted += 1;
        }
        for (t, attempt, kind, msg) in failures {
            if !self.current(lease, t, attempt) {
                out.ignored += 1;
                continue;
            }
            self.finish_in_lease(lease, t);
            out.accepted += 1;
            match kind {
                FailureKind::Retryable => self.requeue(t, &msg),
                FailureKind::Deterministic => {
                    let n = self.deterministic.entry(t).or_insert(0);
                    *n += 1;
                    if *n >= self.cfg.max_deterministic && self.failure.is_none() {
                        self.failure = Some(format!("task {t:?} failed {n} times: {msg}"));
                    }
                    self.requeue(t, &msg);
                }
            }
        }
        Ok(out)
    }

    /// Why the job must stop, if it must.
    pub fn failure(&self) -> Option<&str> {
        self.failure.as_deref()
    }

    pub fn is_step_complete(&self) -> bool {
        self.k.is_some() && !self.tasks.is_empty() && self.fits.len() == self.tasks.len()
    }

    /// Fits finished since the last call (for a checkpoint).
    pub fn take_unsaved(&mut self) -> Vec<(K, R)> {
        let keys = std::mem::take(&mut self.unsaved);
        keys.into_iter()
            .filter_map(|t| self.fits.get(&t).map(|f| (t, f.clone())))
            .collect()
    }

    pub fn fits(&self) -> Vec<(K, R)> {
        self.fits.iter().map(|(&t, f)| (t, f.clone())).collect()
    }

    /// Moves the results out (step assembly; the table holds none after).
    pub fn take_fits(&mut self) -> BTreeMap<K, R> {
        self.unsaved.clear();
        std::mem::take(&mut self.fits)
    }

    pub fn counts(&self) -> Counts {
        let mut c = Counts {
            total: self.tasks.len() as u64,
            ..Counts::default()
        };
        for st in self.tasks.values() {
            match st {
                TaskState::Pending { .. } => c.pending += 1,
                TaskState::Leased { .. } => c.leased += 1,
                TaskState::Done => c.done += 1,
            }
        }
        c
    }

    pub fn retries(&self) -> u64 {
        self.retries
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tandem::regress::lasso::{CellFit, FitDiagnostics};
    use tandem::rmc::training::TaskKey;

    type LeaseTable = super::LeaseTable<TaskKey, CellFit>;
    type Grant = super::Grant<TaskKey>;

    fn key(cell: u32) -> TaskKey {
        TaskKey {
            k: 3,
            roll_pair: 0,
            slot: 0,
            cell,
        }
    }

    fn fit(x: f64) -> CellFit {
        CellFit {
            coef: [x; 36],
            features: None,
            diag: FitDiagnostics {
                r2: 0.5,
                nnz: 3,
                resid_sd: 1.0,
                iterations: 2,
            },
        }
    }

    fn table(n: u32) -> (LeaseTable, Instant) {
        let mut t = LeaseTable::new(LeaseConfig {
            max_tasks_per_lease: 2,
            lease_ttl: Duration::from_secs(10),
            lease_max: Duration::from_secs(100),
            worker_timeout: Duration::from_secs(20),
            max_attempts: 3,
            max_deterministic: 2,
        });
        let tasks: Vec<TaskKey> = (0..n).map(key).collect();
        t.start_step(3, &tasks, BTreeMap::new());
        (t, Instant::now())
    }

    fn grant(t: &mut LeaseTable, w: u64, now: Instant) -> Grant {
        match t.lease(w, 10, now).unwrap() {
            LeaseOutcome::Granted(g) => g,
            LeaseOutcome::Wait => panic!("expected a grant"),
        }
    }

    #[test]
    fn leases_in_canonical_order_and_completes() {
        let (mut t, now) = table(3);
        let w = t.register("a", 1, now);
        let g = grant(&mut t, w, now);
        assert_eq!(g.tasks, vec![(key(0), 1), (key(1), 1)]);
        let g2 = grant(&mut t, w, now);
        assert_eq!(g2.tasks, vec![(key(2), 1)]);
        assert_eq!(t.lease(w, 10, now).unwrap(), LeaseOutcome::Wait);
        let fits = g.tasks.iter().map(|&(k, a)| (k, a, fit(1.0))).collect();
        assert_eq!(t.submit(w, g.lease_id, fits, vec![], now).unwrap().accepted, 2);
        assert!(!t.is_step_complete());
        t.submit(w, g2.lease_id, vec![(key(2), 1, fit(2.0))], vec![], now)
            .unwrap();
        assert!(t.is_step_complete());
        assert_eq!(t.take_unsaved().len(), 3);
        assert!(t.take_unsaved().is_empty());
    }

    #[test]
    fn silent_worker_loses_leases_and_late_results_are_ignored() {
        let (mut t, now) = table(2);
        let a = t.register("a", 1, now);
        let g = grant(&mut t, a, now);
        let b = t.register("b", 1, now);
        // b keeps heartbeating, a goes silent past the worker timeout.
        let later = now + Duration::from_secs(21);
        t.heartbeat(b, &[], later).unwrap();
        assert_eq!(t.expire(later), 1);
        let g2 = grant(&mut t, b, later);
        assert_eq!(g2.tasks, vec![(key(0), 2), (key(1), 2)]);
        // a comes back with the old attempt: unknown worker, nothing counts.
        let stale = vec![(key(0), 1, fit(9.0))];
        assert_eq!(
            t.submit(a, g.lease_id, stale, vec![], later),
            Err(TableError::UnknownWorker(a))
        );
        // b submits one result twice: the duplicate is ignored.
        let r = t
            .submit(
                b,
                g2.lease_id,
                vec![(key(0), 2, fit(1.0)), (key(0), 2, fit(1.0))],
                vec![],
                later,
            )
            .unwrap();
        assert_eq!(
            r,
            SubmitOutcome {
                accepted: 1,
                ignored: 1
            }
        );
        assert_eq!(t.counts().done, 1);
    }

    #[test]
    fn heartbeats_extend_leases_up_to_the_hard_limit() {
        let (mut t, now) = table(1);
        let w = t.register("a", 1, now);
        let g = grant(&mut t, w, now);
        for s in (5..100).step_by(5) {
            let at = now + Duration::from_secs(s);
            assert!(t.heartbeat(w, &[g.lease_id], at).unwrap().is_empty());
            assert_eq!(t.expire(at), 0, "at {s} s");
        }
        let at = now + Duration::from_secs(100);
        t.heartbeat(w, &[g.lease_id], at).unwrap();
        assert_eq!(t.expire(at), 1);
        assert_eq!(t.heartbeat(w, &[g.lease_id], at).unwrap(), vec![g.lease_id]);
        assert_eq!(t.counts().pending, 1);
    }

    #[test]
    fn another_workers_lease_is_refused() {
        let (mut t, now) = table(1);
        let a = t.register("a", 1, now);
        let b = t.register("b", 1, now);
        let g = grant(&mut t, a, now);
        let e = t.submit(b, g.lease_id, vec![(key(0), 1, fit(1.0))], vec![], now);
        assert_eq!(
            e,
            Err(TableError::NotYourLease {
                lease: g.lease_id,
                worker: b
            })
        );
        assert_eq!(t.counts().leased, 1);
    }

    #[test]
    fn retries_are_bounded_and_classified() {
        let (mut t, now) = table(1);
        let w = t.register("a", 1, now);
        // Retryable: attempts 1..=3 allowed, the third failure exceeds the bound.
        for attempt in 1..=3 {
            let g = grant(&mut t, w, now);
            assert_eq!(g.tasks, vec![(key(0), attempt)]);
            let f = vec![(key(0), attempt, FailureKind::Retryable, "io".to_string())];
            t.submit(w, g.lease_id, vec![], f, now).unwrap();
            assert_eq!(t.failure().is_some(), attempt == 3, "attempt {attempt}");
        }
        let (mut t, now) = table(1);
        let w = t.register("a", 1, now);
        for attempt in 1..=2 {
            let g = grant(&mut t, w, now);
            let f = vec![(
                key(0),
                attempt,
                FailureKind::Deterministic,
                "no convergence".to_string(),
            )];
            t.submit(w, g.lease_id, vec![], f, now).unwrap();
        }
        let msg = t.failure().unwrap();
        assert!(
            msg.contains("failed 2 times") && msg.contains("no convergence"),
            "{msg}"
        );
        assert_eq!(t.lease(w, 1, now).unwrap(), LeaseOutcome::Wait);
    }

    #[test]
    fn release_and_checkpoint_resume() {
        let (mut t, now) = table(3);
        let w = t.register("a", 1, now);
        let g = grant(&mut t, w, now);
        t.release(w, g.lease_id, now).unwrap();
        assert_eq!(t.counts().pending, 3);
        // Restart the step with one task recovered from a checkpoint.
        let done: BTreeMap<_, _> = [(key(1), fit(1.0))].into_iter().collect();
        let tasks: Vec<TaskKey> = (0..3).map(key).collect();
        t.start_step(3, &tasks, done);
        let c = t.counts();
        assert_eq!((c.done, c.pending), (1, 2));
        let g = grant(&mut t, w, now);
        assert_eq!(g.tasks, vec![(key(0), 1), (key(2), 1)]);
    }

    #[test]
    fn chunk_tasks_of_both_altitudes_share_the_rules() {
        use std::sync::Arc;
        use tandem::uncoordinated::{ChunkResult, UncoordinatedTask};
        let mut t: super::LeaseTable<UncoordinatedTask, Arc<ChunkResult>> =
            super::LeaseTable::new(LeaseConfig {
                max_tasks_per_lease: 3,
                ..LeaseConfig::default()
            });
        let now = Instant::now();
        let task = |altitude, chunk| UncoordinatedTask {
            altitude,
            k: 4,
            chunk,
        };
        let tasks: Vec<_> = (0..2).flat_map(|a| (0..2).map(move |c| task(a, c))).collect();
        t.start_step(4, &tasks, BTreeMap::new());
        let w = t.register("a", 1, now);
        let LeaseOutcome::Granted(g) = t.lease(w, 10, now).unwrap() else {
            panic!("expected a grant")
        };
        // Canonical order: altitude 0's chunks, then altitude 1's.
        assert_eq!(g.tasks, vec![(task(0, 0), 1), (task(0, 1), 1), (task(1, 0), 1)]);
        let result = |k: UncoordinatedTask| {
            Arc::new(ChunkResult {
                task: k,
                values: vec![1.0; 3],
                actions: vec![0; 3],
            })
        };
        let fits = g.tasks.iter().map(|&(k, a)| (k, a, result(k))).collect();
        t.submit(w, g.lease_id, fits, vec![], now).unwrap();
        // A lost lease of the last chunk comes back with attempt 2.
        let LeaseOutcome::Granted(g2) = t.lease(w, 10, now).unwrap() else {
            panic!("expected a grant")
        };
        t.release(w, g2.lease_id, now).unwrap();
        let LeaseOutcome::Granted(g3) = t.lease(w, 10, now).unwrap() else {
            panic!("expected a grant")
        };
        assert_eq!(g3.tasks, vec![(task(1, 1), 2)]);
        t.submit(
            w,
            g3.lease_id,
            vec![(task(1, 1), 2, result(task(1, 1)))],
            vec![],
            now,
        )
        .unwrap();
        assert!(t.is_step_complete());
        assert_eq!(t.take_unsaved().len(), 4);
        let all = t.take_fits();
        assert_eq!(all.keys().copied().collect::<Vec<_>>(), tasks);
        assert!(t.fits().is_empty());
    }
}
