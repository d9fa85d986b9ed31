//! A job's kind where it meets the coordinator: the context its tasks run
//! in ([`JobContext`], matched in one macro), its lease table ([`Table`]) and
//! what the kind adds to the driver and the service ([`StepKind`]).

use super::driver::JobState;
use crate::lease::{Counts, LeaseConfig, LeaseTable, TableError, WorkerEntry};
use anyhow::{anyhow, bail, Result};
use std::collections::BTreeMap;
use std::sync::Arc;
use std::time::Instant;
use tandem::job::problem::BackwardProblem;
use tandem::regress::lasso::CellFit;
use tandem::rmc::policy::StepBlob;
use tandem::rmc::training::{TaskKey, TrainingContext};
use tandem::store::{JobKind, Manifest};
use tandem::uncoordinated::{ChunkResult, UncoordinatedContext, UncoordinatedStep, UncoordinatedTask};
use tandem_proto::{WireProblem, MAX_RESULT_BYTES};

/// What a job trains: its kind, with the context its tasks run in. A new
/// job kind enters here and nowhere else: one variant (its arm in
/// `with_context!`), its [`StepKind`] (and the service's `ServeKind`)
/// impl, and its [`Table`].
pub enum JobContext {
    Coordinated(Arc<TrainingContext>),
    Uncoordinated(Arc<UncoordinatedContext>),
}

/// `$e` on the job's context, whatever its kind: the one place a job's
/// kind is matched (each arm is the same generic code, typed by its kind).
macro_rules! with_context {
    ($context:expr, $ctx:ident => $e:expr) => {
        match $context {
            $crate::job::JobContext::Coordinated($ctx) => $e,
            $crate::job::JobContext::Uncoordinated($ctx) => $e,
        }
    };
}
pub(crate) use with_context;

fn kind_of<P: BackwardProblem>(_: &P) -> JobKind {
    P::KIND
}

impl JobContext {
    /// The uncoordinated baseline's context, refused if one chunk's result
    /// could not travel in one submission.
    pub fn uncoordinated(ctx: UncoordinatedContext) -> Result<JobContext> {
        if ctx.max_chunk_bytes() > MAX_RESULT_BYTES {
            bail!(
                "uncoordinated.chunk_states = {}: a chunk's result would be {} bytes, over the {MAX_RESULT_BYTES}-byte submission limit (5 bytes a state): use at most {}",
                ctx.config.uncoordinated.chunk_states,
                ctx.max_chunk_bytes(),
                MAX_RESULT_BYTES / 5
            );
        }
        Ok(JobContext::Uncoordinated(Arc::new(ctx)))
    }

    pub fn kind(&self) -> JobKind {
        with_context!(self, c => kind_of(&**c))
    }

    pub fn horizon(&self) -> usize {
        with_context!(self, c => BackwardProblem::horizon(&**c))
    }

    /// Work of step `k` (transitions, or grid lookups) and its task count.
    pub(super) fn step_work(&self, k: usize) -> (u64, u64) {
        with_context!(self, c => c.step_work(k))
    }
}

pub type CellTable = LeaseTable<TaskKey, CellFit>;
pub type ChunkTable = LeaseTable<UncoordinatedTask, Arc<ChunkResult>>;

/// The lease table of the job's kind.
pub enum Table {
    Cells(CellTable),
    Chunks(ChunkTable),
}

/// A job kind where it meets the coordinator: the library's problem
/// ([`BackwardProblem`]: tasks, checks, checkpoints, commits, the policy)
/// with its wire form ([`WireProblem`]), its lease table inside [`Table`],
/// and what its workers fetch for a step. Everything else of the driver
/// and the service is written once over it.
pub trait StepKind: WireProblem {
    /// This kind's lease table (`None`: the job's table is another kind's).
    fn table(t: &mut Table) -> Option<&mut LeaseTable<Self::Task, Self::Result>>;
    /// Sets what workers fetch for step `k` (the later `Q`s, or the next
    /// step's tables) on the job's state as the step starts.
    fn set_step_inputs(&self, st: &mut JobState, k: usize, m: &Manifest, steps: &BTreeMap<usize, Self::Step>);
    fn log_committed(k: usize, step: &Self::Step, version: u64);
}

/// This kind's table of the job, or the internal error that the job's
/// context and table differ in kind (they are built together in
/// [`Job::new`](super::Job::new)).
pub(super) fn table_of<P: StepKind>(t: &mut Table) -> Result<&mut LeaseTable<P::Task, P::Result>> {
    P::table(t).ok_or_else(|| anyhow!("internal: a {} job without its lease table", P::KIND))
}

/// The coordinated policy: workers fetch the later steps' `Q`s.
impl StepKind for TrainingContext {
    fn table(t: &mut Table) -> Option<&mut CellTable> {
        match t {
            Table::Cells(t) => Some(t),
            Table::Chunks(_) => None,
        }
    }

    fn set_step_inputs(&self, st: &mut JobState, k: usize, m: &Manifest, _: &BTreeMap<usize, StepBlob>) {
        st.later = m
            .steps
            .range(k + 1..self.config.timing.horizon)
            .map(|(&t, hex)| (t, hex.clone()))
            .collect();
    }

    fn log_committed(k: usize, blob: &StepBlob, version: u64) {
        let s = &blob.summary;
        tracing::info!(
            k,
            fits = s.fits,
            mean_r2 = s.mean_r2,
            min_r2 = s.min_r2,
            mean_nnz = s.mean_nnz,
            resid_sd = s.mean_resid_sd,
            manifest = version,
            "step committed"
        );
    }
}

/// The uncoordinated baseline: workers fetch the next step's value tables
/// (step `K-1`'s, `V_K`, they compute).
impl StepKind for UncoordinatedContext {
    fn table(t: &mut Table) -> Option<&mut ChunkTable> {
        match t {
            Table::Chunks(t) => Some(t),
            Table::Cells(_) => None,
        }
    }

    fn set_step_inputs(
        &self,
        st: &mut JobState,
        k: usize,
        _: &Manifest,
        steps: &BTreeMap<usize, UncoordinatedStep>,
    ) {
        st.next_tables = steps
            .get(&(k + 1))
            .map(|s| {
                s.index
                    .tables
                    .iter()
                    .enumerate()
                    .map(|(a, h)| (a, k + 1, h.clone()))
                    .collect()
            })
            .unwrap_or_default();
    }

    fn log_committed(k: usize, s: &UncoordinatedStep, version: u64) {
        tracing::info!(
            k,
            table0 = s.index.tables[0],
            table1 = s.index.tables[1],
            manifest = version,
            "step committed"
        );
    }
}

/// The key-independent part of the table, for either kind.
macro_rules! each {
    ($table:expr, $t:ident => $e:expr) => {
        match $table {
            Table::Cells($t) => $e,
            Table::Chunks($t) => $e,
        }
    };
}

impl Table {
    pub(super) fn new(kind: JobKind, cfg: LeaseConfig) -> Table {
        match kind {
            JobKind::Coordinated => Table::Cells(LeaseTable::new(cfg)),
            JobKind::Uncoordinated => Table::Chunks(LeaseTable::new(cfg)),
        }
    }

    pub fn config(&self) -> &LeaseConfig {
        each!(self, t => t.config())
    }

    pub fn register(&mut self, name: &str, threads: u32, now: Instant) -> u64 {
        each!(self, t => t.register(name, threads, now))
    }

    pub fn heartbeat(&mut self, worker: u64, leases: &[u64], now: Instant) -> Result<Vec<u64>, TableError> {
        each!(self, t => t.heartbeat(worker, leases, now))
    }

    pub fn release(&mut self, worker: u64, lease: u64, now: Instant) -> Result<(), TableError> {
        each!(self, t => t.release(worker, lease, now))
    }

    pub fn check_holder(&self, worker: u64, lease: u64) -> Result<(), TableError> {
        each!(self, t => t.check_holder(worker, lease))
    }

    pub fn expire(&mut self, now: Instant) -> usize {
        each!(self, t => t.expire(now))
    }

    pub fn idle(&mut self) {
        each!(self, t => t.idle())
    }

    pub fn step(&self) -> Option<usize> {
        each!(self, t => t.step())
    }

    pub fn failure(&self) -> Option<&str> {
        each!(self, t => t.failure())
    }

    pub fn is_step_complete(&self) -> bool {
        each!(self, t => t.is_step_complete())
    }

    pub fn counts(&self) -> Counts {
        each!(self, t => t.counts())
    }

    pub fn retries(&self) -> u64 {
        each!(self, t => t.retries())
    }

    pub fn has_workers(&self) -> bool {
        each!(self, t => t.has_workers())
    }

    pub fn workers(&self) -> Vec<(u64, WorkerEntry, usize)> {
        each!(self, t => t.workers().map(|(id, w, n)| (id, w.clone(), n)).collect())
    }
}
