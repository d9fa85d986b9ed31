//! A backward-induction problem as a distributed job runs it, the one
//! shape every job kind has: the tasks of a step, running a task on a
//! worker, checking a result that arrives, checkpoints of a step in
//! progress, committing a finished step, and assembling the policy from
//! every step. The coordinated policy (`training::TrainingContext`: cell
//! tasks, `StepQ` steps) and the uncoordinated baseline
//! (`uncoordinated::UncoordinatedContext`: grid chunk tasks, value-table
//! steps) implement it; the job driver, the service and the worker lease
//! loop are written once over it, and the kind is matched only where a job
//! is opened or a worker builds the job's context.
//!
//! Everything here is pure computation: storing blobs and the wire form of
//! tasks and results belong to the callers (this crate knows no RPC).

use crate::regress::lasso::LassoWorkspace;
use crate::store::{sha256_hex, JobKind};
use std::collections::BTreeMap;
use std::fmt::Debug;
use std::hash::Hash;

/// A backward-step problem: step `k = K-1` down to 0, each step's tasks
/// reading only later steps' results.
pub trait BackwardProblem: Send + Sync + Sized + 'static {
    /// One unit of work; its identity keys its random streams, so a result
    /// depends on nothing else (worker, thread, retry).
    type Task: Copy + Ord + Hash + Debug + Send + Sync + 'static;
    /// A task's result as a worker produces it and checkpoints keep it:
    /// plain numbers, trusted by nobody until [`Self::check`] passes them.
    type Record: Send + 'static;
    /// A checked result, as the coordinator holds it until the step commits.
    type Result: Clone + Send + Sync + 'static;
    /// What a step's tasks read of the later steps (`Q_{k+1..K-1}`, or the
    /// `V_{k+1}` tables by altitude index).
    type Later: Send + Sync + 'static;
    /// A committed step, as the driver keeps it until the policy.
    type Step: Send + 'static;
    type Error: std::error::Error + Send + Sync + 'static;

    const KIND: JobKind;

    fn horizon(&self) -> usize;
    /// Every task of step `k`, in canonical order.
    fn step_tasks(&self, k: usize) -> Vec<Self::Task>;
    /// The work of step `k` for progress and throughput: (work units -
    /// transitions or grid lookups -, tasks).
    fn step_work(&self, k: usize) -> (u64, u64);

    /// Runs one task (a pure function of the job and the task's identity;
    /// `ws` is per-thread scratch that problems without fits leave unused).
    fn run_task(
        &self,
        ws: &mut LassoWorkspace,
        later: &Self::Later,
        task: Self::Task,
    ) -> Result<Self::Record, Self::Error>;
    /// Breaks a record the way a faulty worker might (the e2e tests'
    /// fault injection: only tandem-worker's `test-hooks` feature calls it,
    /// so no build a user runs has a caller): [`Self::check`]
    /// must refuse the result.
    fn malform(record: &mut Self::Record);
    /// A record of step `k` from a worker or a checkpoint, checked (task of
    /// this step, dimensions, finiteness, ranges) and converted.
    fn check(&self, k: usize, record: Self::Record) -> Result<(Self::Task, Self::Result), Self::Error>;

    /// The checkpoint blob of step `k`'s finished results.
    fn encode_checkpoint(k: usize, results: Done<Self>) -> Result<Vec<u8>, Self::Error>;
    /// A checkpoint blob's results, each checked like a worker's.
    fn decode_checkpoint(&self, bytes: &[u8], k: usize) -> Result<Done<Self>, Self::Error>;

    /// Step `k` from all its results (any order in, canonical order used).
    fn commit_step(
        &self,
        k: usize,
        results: BTreeMap<Self::Task, Self::Result>,
    ) -> Result<CommittedStep<Self::Step>, Self::Error>;
    /// A committed step read back from its blob (the one a manifest names).
    fn decode_step(&self, k: usize, bytes: &[u8]) -> Result<Self::Step, Self::Error>;
    /// The blobs a committed step names besides its own, by content hash
    /// (none for a coordinated step; the value tables of an uncoordinated
    /// one).
    fn step_parts(step: &Self::Step) -> Vec<String>;
    /// A step read back, given its parts' bytes (verified by the store),
    /// for when the step is the lowest one committed: what the next step or
    /// the policy reads of it is checked, and kept where the policy needs it.
    fn with_parts(&self, k: usize, step: Self::Step, parts: Vec<Vec<u8>>) -> Result<Self::Step, Self::Error>;
    /// The policy from every step `0..K`: its digest and file bytes.
    fn policy(&self, steps: BTreeMap<usize, Self::Step>) -> Result<(String, Vec<u8>), Self::Error>;
}

/// Finished tasks of a step with their checked results.
pub type Done<P> = Vec<(<P as BackwardProblem>::Task, <P as BackwardProblem>::Result)>;

/// A committed step: what the driver keeps, the blob the manifest names,
/// and the blobs that blob names (stored first; named by content).
pub struct CommittedStep<S> {
    pub step: S,
    pub blob: Vec<u8>,
    pub parts: Vec<Vec<u8>>,
}

/// The store names of a step's parts (content hashes, as `put_blob` names
/// them), for the step blob to refer to.
pub fn part_names(parts: &[Vec<u8>]) -> Vec<String> {
    parts.iter().map(|p| sha256_hex(p)).collect()
}
