//! One training job on the coordinator: opening it in the store (new or
//! resumed), the step driver (lease table -> checkpoints -> step commits ->
//! the final policy), and the status it reports.
//!
//! Two kinds of job share the machinery (lease table, checkpoints,
//! commits, resume): the coordinated policy (cell tasks, `StepQ` steps)
//! and the uncoordinated baseline (grid chunk tasks; each step is a small
//! `StepTables` index blob naming one `ValueTable` blob per altitude).
//!
//! The driver is the only writer of the job's manifests. Every commit is a
//! new manifest written with `PutMode::Create`; losing that race means
//! another coordinator is writing the same job, and the job stops rather
//! than interleave.
//!
//! One file a concern: `context` (the job's kind: [`JobContext`], the lease
//! [`Table`] of its kind and [`StepKind`], the little a kind adds),
//! `open` ([`open_job`]: the inputs stored, the manifest found or made,
//! the job lease), `inputs` (the one home of a job's inputs: config, roll
//! library and what it takes from other jobs by content, resolved and
//! checked by [`resolve_inputs`]; what workers are told at registration),
//! `status` (what the job reports), `stored` (a finished job's policy
//! read back by reference, verified), `verify` (every object a manifest
//! names read back: what `store verify` reports and what makes a complete
//! job with damage be repaired) and `driver` ([`Job`]: the step loop,
//! checkpoints and commits).

mod context;
mod driver;
mod inputs;
mod open;
mod status;
pub mod stored;
mod verify;

pub(crate) use context::with_context;
pub use context::{CellTable, ChunkTable, JobContext, StepKind, Table};
pub use driver::{Job, JobOptions, JobState};
pub use inputs::{resolve_inputs, same_model, Dependencies, Dependency, JobInputs, ResolvedInputs};
pub use open::{open_job, OpenedJob, StartMode, JOB_LEASE_TTL};
pub use status::{JobStatus, Phase, WorkerStatus};
pub use verify::{check_objects, Checked, Finding};
