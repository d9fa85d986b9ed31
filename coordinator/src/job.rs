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

use crate::lease::{Counts, LeaseConfig, LeaseTable, TableError, WorkerEntry};
use anyhow::{anyhow, bail, Context, Result};
use std::collections::{BTreeMap, HashSet, VecDeque};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant};
use tandem::job::problem::BackwardProblem;
use tandem::regress::lasso::CellFit;
use tandem::rmc::policy::{config_hash, StepBlob};
use tandem::rmc::training::{TaskKey, TrainingContext};
use tandem::store::job_lease::{JobLease, JobLeaseError};
use tandem::store::{JobKind, Manifest, PolicyStore, StepProgress, MANIFEST_SCHEMA};
use tandem::uncoordinated::{ChunkResult, UncoordinatedContext, UncoordinatedStep, UncoordinatedTask};
use tandem::{Config, RollLibrary};
use tandem_proto::{WireProblem, MAX_RESULT_BYTES};

/// What a job trains, with the context its tasks run in.
pub enum Model {
    Coordinated(Arc<TrainingContext>),
    Uncoordinated(Arc<UncoordinatedContext>),
}

/// `$e` on the model's context, whatever its kind: the one place a job's
/// kind is matched (each arm is the same generic code, typed by its kind).
macro_rules! with_model {
    ($model:expr, $ctx:ident => $e:expr) => {
        match $model {
            $crate::job::Model::Coordinated($ctx) => $e,
            $crate::job::Model::Uncoordinated($ctx) => $e,
        }
    };
}
pub(crate) use with_model;

fn kind_of<P: BackwardProblem>(_: &P) -> JobKind {
    P::KIND
}

impl Model {
    /// The uncoordinated model, refused if one chunk's result could not
    /// travel in one submission.
    pub fn uncoordinated(ctx: UncoordinatedContext) -> Result<Model> {
        if ctx.max_chunk_bytes() > MAX_RESULT_BYTES {
            bail!(
                "uncoordinated.chunk_states = {}: a chunk's result would be {} bytes, over the {MAX_RESULT_BYTES}-byte submission limit (5 bytes a state): use at most {}",
                ctx.config.uncoordinated.chunk_states,
                ctx.max_chunk_bytes(),
                MAX_RESULT_BYTES / 5
            );
        }
        Ok(Model::Uncoordinated(Arc::new(ctx)))
    }

    pub fn kind(&self) -> JobKind {
        with_model!(self, c => kind_of(&**c))
    }

    pub fn horizon(&self) -> usize {
        with_model!(self, c => BackwardProblem::horizon(&**c))
    }

    /// Work of step `k` (transitions, or grid lookups) and its task count.
    fn step_work(&self, k: usize) -> (u64, u64) {
        with_model!(self, c => c.step_work(k))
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
/// model and table differ in kind (they are built together in [`Job::new`]).
fn table_of<P: StepKind>(t: &mut Table) -> Result<&mut LeaseTable<P::Task, P::Result>> {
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
    fn new(kind: JobKind, cfg: LeaseConfig) -> Table {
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

/// How a train command treats an existing job of the same name.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StartMode {
    /// Start a new job; an existing one with other inputs is an error (one
    /// that is complete with the same inputs is reported as done).
    New,
    /// Continue an existing job; a missing one is an error.
    Resume,
    /// Continue the job if it exists, else start it (restarts under an
    /// orchestrator).
    ResumeIfExists,
}

/// The job's inputs stored and its newest manifest (a fresh one if new).
pub struct OpenedJob {
    pub manifest: Manifest,
    pub config: Config,
    pub library: RollLibrary,
    /// This coordinator's hold on the job; `None` when the job is complete
    /// (nothing will be written).
    pub lease: Option<JobLease>,
}

/// How long a coordinator's job lease lasts without renewal (renewed every
/// third of it): a coordinator that dies on another host locks the job
/// for at most this long.
pub const JOB_LEASE_TTL: Duration = Duration::from_secs(30);

/// Stores the job inputs and finds or creates the job's manifest.
pub async fn open_job(
    store: &PolicyStore,
    job: &str,
    cfg: &Config,
    lib: &RollLibrary,
    kind: JobKind,
    mode: StartMode,
) -> Result<OpenedJob> {
    // The stored config names an imported library by content, not path.
    let cfg = &cfg.with_library_content(&lib.content_hash());
    // Inputs first, so a manifest never names a blob that is not there.
    let config_blob = store.put_blob(cfg.to_toml().as_bytes()).await?;
    let roll_library_blob = store.put_blob(lib.to_csv().as_bytes()).await?;
    let latest = store.latest(job).await?;
    let same_inputs = |m: &Manifest| m.config_blob == config_blob && m.roll_library_blob == roll_library_blob;
    if let Some(m) = latest.as_ref().filter(|m| m.kind != kind) {
        let flag = match m.kind {
            JobKind::Coordinated => "without --baseline",
            JobKind::Uncoordinated => "with --baseline uncoordinated",
        };
        let a = |k: JobKind| match k {
            JobKind::Coordinated => "a coordinated",
            JobKind::Uncoordinated => "an uncoordinated",
        };
        bail!(
            "job `{job}` in {} is {} job, not {} one: train it {flag}, or choose another --job",
            store.url(),
            a(m.kind),
            a(kind)
        );
    }
    // A complete job whose policy blob is damaged is rebuilt from its
    // committed steps (bit-identical, so the digest is kept), not reported
    // as complete while every command that reads the policy fails.
    let mut rebuilding = false;
    let latest = match latest {
        Some(mut m) if m.policy_digest.is_some() => {
            let hex = m.policy_blob.clone().unwrap_or_default();
            match store.get_blob(&hex).await {
                Ok(_) => Some(m),
                Err(e) if e.is_damage() => {
                    tracing::warn!(job, error = %e, "the policy blob is unreadable; rebuilding it from the committed steps");
                    m.policy_blob = None;
                    m.policy_digest = None;
                    rebuilding = true;
                    Some(m)
                }
                Err(e) => return Err(e.into()),
            }
        }
        other => other,
    };
    let manifest = match (latest, mode) {
        // Same inputs, already complete: nothing to do (re-running the
        // README's command is harmless).
        (Some(m), StartMode::New) if m.policy_digest.is_some() && same_inputs(&m) => m,
        // A rebuild of a damaged policy (only its blob was cleared above).
        (Some(m), StartMode::New) if rebuilding && same_inputs(&m) => m,
        (Some(m), StartMode::New) => bail!(
            "job `{job}` already exists in {} (manifest version {}, {}); pass --resume to continue it or choose another --job",
            store.url(),
            m.version,
            if m.policy_digest.is_some() { "complete, other inputs" } else { "in progress" }
        ),
        (None, StartMode::Resume) => bail!("--resume: job `{job}` not found in {}", store.url()),
        (Some(m), StartMode::Resume | StartMode::ResumeIfExists) => {
            check_resume(store, &m, cfg, &config_blob, &roll_library_blob, lib).await?;
            m
        }
        (None, StartMode::New | StartMode::ResumeIfExists) => Manifest {
            schema: MANIFEST_SCHEMA,
            job: job.to_string(),
            version: 0,
            kind,
            config_blob,
            roll_library_blob,
            roll_library_hash: lib.content_hash(),
            steps: BTreeMap::new(),
            policy_blob: None,
            policy_digest: None,
            in_progress: None,
        },
    };
    let lease = match manifest.policy_digest {
        Some(_) => None,
        None => Some(JobLease::acquire(store, job, JOB_LEASE_TTL).await?),
    };
    Ok(OpenedJob {
        manifest,
        config: cfg.clone(),
        library: lib.clone(),
        lease,
    })
}

/// A resume must use exactly the inputs the job started with.
async fn check_resume(
    store: &PolicyStore,
    m: &Manifest,
    cfg: &Config,
    config_blob: &str,
    roll_library_blob: &str,
    lib: &RollLibrary,
) -> Result<()> {
    if m.config_blob != config_blob {
        let old = store.get_blob(&m.config_blob).await?;
        let old = Config::from_toml_bytes(old, &format!("stored config blob {}", m.config_blob))?;
        let diff = old.diff(cfg).join("; ");
        bail!(
            "--resume: the config differs from the one job `{}` started with ({diff}); config hash {} vs {}",
            m.job,
            config_hash(&old),
            config_hash(cfg)
        );
    }
    if m.roll_library_blob != roll_library_blob || m.roll_library_hash != lib.content_hash() {
        bail!(
            "--resume: the roll library differs from the one job `{}` started with (hash {} vs {})",
            m.job,
            m.roll_library_hash,
            lib.content_hash()
        );
    }
    Ok(())
}

/// Coordinator settings beyond the lease rules.
#[derive(Debug, Clone)]
pub struct JobOptions {
    pub lease: LeaseConfig,
    pub heartbeat_interval: Duration,
    /// Finished task results are saved at most this often (and always
    /// when a step completes).
    pub checkpoint_interval: Duration,
    /// The store URL workers are told to open.
    pub store_url: String,
}

impl Default for JobOptions {
    fn default() -> Self {
        JobOptions {
            lease: LeaseConfig::default(),
            heartbeat_interval: Duration::from_secs(2),
            checkpoint_interval: Duration::from_secs(5),
            store_url: String::new(),
        }
    }
}

#[derive(Debug, Clone, PartialEq)]
pub enum Phase {
    Starting,
    Running,
    Complete { digest: String },
    Failed { error: String },
}

/// What the job hands every worker at registration (the wire form is the
/// service's business).
#[derive(Debug, Clone, PartialEq)]
pub struct JobInputs {
    pub job: String,
    /// The store URL workers are told to open.
    pub store_url: String,
    pub config_blob: String,
    pub roll_library_blob: String,
    pub roll_library_hash: String,
    pub kind: JobKind,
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

/// How often a step without live workers is logged.
const NO_WORKERS_WARN: Duration = Duration::from_secs(30);

/// What the RPC handlers and the driver share.
pub struct JobState {
    pub table: Table,
    pub phase: Phase,
    /// Committed later steps for the step in progress: (k, blob), ascending.
    pub later: Vec<(usize, String)>,
    /// Uncoordinated job: the `V_{k+1}` table blob of each altitude,
    /// (altitude, k + 1, blob); empty for k + 1 = K.
    pub next_tables: Vec<(usize, usize, String)>,
    pub steps_done: usize,
    transitions_done: u64,
    rate: VecDeque<(Instant, u64)>,
    /// Workers told that the job is over.
    pub told_over: HashSet<u64>,
    /// Since when a running step has had no live worker (None: it has
    /// one), so a job nobody works on says so instead of waiting mutely.
    pub no_workers_since: Option<Instant>,
    no_workers_warned: u32,
}

/// A job being served.
pub struct Job {
    pub name: String,
    pub store: PolicyStore,
    pub model: Model,
    pub inputs: JobInputs,
    /// Most tasks in one lease, so that their results stay within
    /// `MAX_RESULT_BYTES` (binding for uncoordinated chunks; at least 1,
    /// see `Model::uncoordinated`).
    pub max_tasks_per_lease: usize,
    pub opts: JobOptions,
    state: Mutex<JobState>,
    /// Wakes the driver when results arrive.
    pub wake: tokio::sync::Notify,
    /// Wakes lease requests waiting for work: a step started, tasks went
    /// back to pending, or the job ended.
    pub leasable: tokio::sync::Notify,
    /// Work per task of each step.
    per_task: Vec<u64>,
    /// Work of each step, by `k`: transitions (coordinated) or grid lookups.
    step_work: Vec<u64>,
    /// This coordinator's hold on the job (None for a complete job).
    lease: tokio::sync::Mutex<Option<JobLease>>,
}

impl Job {
    pub fn new(store: PolicyStore, opened: &OpenedJob, model: Model, opts: JobOptions) -> Arc<Job> {
        let m = &opened.manifest;
        let horizon = model.horizon();
        let work: Vec<(u64, u64)> = (0..horizon).map(|k| model.step_work(k)).collect();
        let per_task: Vec<u64> = work.iter().map(|&(w, n)| w / n.max(1)).collect();
        let done: u64 = m.steps.keys().filter_map(|&k| work.get(k)).map(|w| w.0).sum();
        let kind = model.kind();
        let max_tasks_per_lease =
            with_model!(&model, c => (MAX_RESULT_BYTES / c.max_payload_bytes().max(1)).max(1));
        let inputs = JobInputs {
            job: m.job.clone(),
            store_url: opts.store_url.clone(),
            config_blob: m.config_blob.clone(),
            roll_library_blob: m.roll_library_blob.clone(),
            roll_library_hash: m.roll_library_hash.clone(),
            kind,
        };
        Arc::new(Job {
            name: m.job.clone(),
            store,
            per_task,
            step_work: work.iter().map(|w| w.0).collect(),
            model,
            inputs,
            max_tasks_per_lease,
            state: Mutex::new(JobState {
                table: Table::new(kind, opts.lease.clone()),
                phase: Phase::Starting,
                later: Vec::new(),
                next_tables: Vec::new(),
                steps_done: m.steps.len(),
                transitions_done: done,
                rate: VecDeque::new(),
                told_over: HashSet::new(),
                no_workers_since: None,
                no_workers_warned: 0,
            }),
            opts,
            lease: tokio::sync::Mutex::new(opened.lease.clone()),
            wake: tokio::sync::Notify::new(),
            leasable: tokio::sync::Notify::new(),
        })
    }

    /// The shared state; a poisoned lock means a handler panicked, and the
    /// table is still consistent (every mutation is one call), so go on.
    pub fn lock(&self) -> MutexGuard<'_, JobState> {
        self.state.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Tells waiting lease requests to look again.
    pub fn kick_leasers(&self) {
        self.leasable.notify_waiters();
    }

    /// Counts finished tasks for throughput.
    pub fn record_done(&self, st: &mut JobState, k: usize, n: u64) {
        st.transitions_done += n * self.per_task.get(k).copied().unwrap_or(0);
    }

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
            kind: self.model.kind(),
            state,
            phase: st.phase.clone(),
            horizon: self.model.horizon(),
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

    async fn commit(&self, m: &mut Manifest) -> Result<()> {
        m.version += 1;
        self.store.commit(m).await.with_context(|| {
            format!(
                "committing manifest {} of job `{}` (is another coordinator running this job?)",
                m.version, m.job
            )
        })
    }

    /// Saves results finished since the last checkpoint as a blob plus a
    /// new manifest naming it.
    async fn checkpoint<P: StepKind>(
        &self,
        m: &mut Manifest,
        k: usize,
        unsaved: Vec<(P::Task, P::Result)>,
    ) -> Result<()> {
        if unsaved.is_empty() {
            return Ok(());
        }
        // Chunk batches can be large: encode off the RPC runtime.
        let bytes = tokio::task::spawn_blocking(move || P::encode_checkpoint(k, unsaved))
            .await
            .context("encoding a checkpoint")??;
        let hex = self.store.put_blob(&bytes).await?;
        let p = m.in_progress.get_or_insert(StepProgress {
            k,
            checkpoints: Vec::new(),
        });
        p.checkpoints.push(hex);
        self.commit(m).await
    }

    /// Results of step `k` saved in the manifest's checkpoints (resume),
    /// validated exactly like a worker's.
    async fn recover<P: StepKind>(
        &self,
        ctx: &P,
        m: &Manifest,
        k: usize,
    ) -> Result<BTreeMap<P::Task, P::Result>> {
        let mut out = BTreeMap::new();
        let Some(p) = m.in_progress.as_ref().filter(|p| p.k == k) else {
            return Ok(out);
        };
        for hex in &p.checkpoints {
            let bytes = self.store.get_blob(hex).await?;
            let results = ctx
                .decode_checkpoint(&bytes, k)
                .with_context(|| format!("checkpoint blob {hex}"))?;
            out.extend(results);
        }
        Ok(out)
    }

    /// Leases step `k` out until every task is done: expiry ticks,
    /// checkpoints, and a stop (after checkpointing) when the table fails.
    async fn run_step<P: StepKind>(&self, manifest: &mut Manifest, k: usize) -> Result<()> {
        // The step's tasks are in the table: wake the waiting leasers.
        self.kick_leasers();
        let mut last_checkpoint = Instant::now();
        loop {
            // Wake on results or on the expiry tick, whichever first.
            let _ = tokio::time::timeout(Duration::from_millis(200), self.wake.notified()).await;
            let (complete, unsaved, failure) = {
                let mut st = self.lock();
                let now = Instant::now();
                let expired = st.table.expire(now);
                if expired > 0 {
                    tracing::warn!(k, expired, "leases expired; tasks go back to pending");
                    self.kick_leasers();
                }
                self.watch_workers(&mut st, k, now);
                let complete = st.table.is_step_complete();
                let due = complete || last_checkpoint.elapsed() >= self.opts.checkpoint_interval;
                let failure = st.table.failure().map(String::from);
                let unsaved = if due || failure.is_some() {
                    Some(table_of::<P>(&mut st.table)?.take_unsaved())
                } else {
                    None
                };
                (complete, unsaved, failure)
            };
            if let Some(f) = failure {
                // Keep the progress, then stop.
                if let Some(u) = unsaved {
                    self.checkpoint::<P>(manifest, k, u).await?;
                }
                return Err(self.fail(format!(
                    "step {k}: {f}; finished tasks are checkpointed, fix the cause and --resume"
                )));
            }
            if complete {
                return Ok(());
            }
            if let Some(u) = unsaved.filter(|u| !u.is_empty()) {
                self.checkpoint::<P>(manifest, k, u).await?;
                last_checkpoint = Instant::now();
            }
        }
    }

    /// Keeps `no_workers_since` and logs, every [`NO_WORKERS_WARN`], how
    /// long the step has had no live worker.
    fn watch_workers(&self, st: &mut JobState, k: usize, now: Instant) {
        if st.table.has_workers() {
            st.no_workers_since = None;
            st.no_workers_warned = 0;
            return;
        }
        let since = *st.no_workers_since.get_or_insert(now);
        let idle = now.saturating_duration_since(since);
        if idle >= NO_WORKERS_WARN * (st.no_workers_warned + 1) {
            st.no_workers_warned += 1;
            tracing::warn!(
                k,
                "no live workers for {} s: start workers with `tandem-worker --coordinator URL` (TANDEM_TOKEN set)",
                idle.as_secs()
            );
        }
    }

    /// How often [`renew_lease`](Self::renew_lease) must run.
    pub async fn lease_period(&self) -> Option<Duration> {
        self.lease.lock().await.as_ref().map(|l| l.ttl() / 3)
    }

    /// Extends the job lease. Losing it to another coordinator is an
    /// error; a store that does not answer is only logged (the next
    /// renewal, or the next commit, finds out what happened).
    pub async fn renew_lease(&self) -> Result<()> {
        let mut guard = self.lease.lock().await;
        let Some(l) = guard.as_mut() else {
            return Ok(());
        };
        match l.renew().await {
            Ok(()) => Ok(()),
            Err(e @ JobLeaseError::Lost { .. }) => Err(e.into()),
            Err(e) => {
                tracing::warn!(error = %e, "could not renew the job lease; retrying");
                Ok(())
            }
        }
    }

    /// Gives the job lease up so a later coordinator need not wait for it
    /// to expire.
    pub async fn release_lease(&self) {
        if let Some(l) = self.lease.lock().await.take() {
            if let Err(e) = l.release().await {
                tracing::warn!(error = %e, "could not release the job lease; it expires by itself");
            }
        }
    }

    /// Ends the job as failed (the driver's error, or from outside it: a
    /// local worker or the server task died), unless it already failed:
    /// workers are told at their next call, and the checkpointed progress
    /// stays for `--resume`.
    pub fn abort(&self, error: &str) {
        let mut st = self.lock();
        if matches!(st.phase, Phase::Starting | Phase::Running) {
            st.phase = Phase::Failed {
                error: error.to_string(),
            };
        }
        st.table.idle();
        drop(st);
        self.kick_leasers();
    }

    /// A committed step's blob, or `None` when it is damaged: the step is
    /// then trained again from the later steps, which reproduces it bit
    /// for bit under the same name (tasks are pure functions of the job
    /// seed and their key), so the repair changes no digest.
    async fn step_blob(&self, k: usize, hex: &str) -> Result<Option<Vec<u8>>> {
        match self.store.get_blob(hex).await {
            Ok(b) => Ok(Some(b)),
            Err(e) if e.is_damage() => {
                tracing::warn!(k, error = %e, "a committed step's blob is unreadable; training the step again");
                Ok(None)
            }
            Err(e) => Err(e.into()),
        }
    }

    /// Marks the job failed; the error then ends [`Job::drive`], which wakes
    /// the waiting leasers.
    fn fail(&self, error: String) -> anyhow::Error {
        self.lock().phase = Phase::Failed { error: error.clone() };
        anyhow!(error)
    }

    /// A step is committed: count it, and lease nothing until the next.
    fn step_done(&self) {
        let mut st = self.lock();
        st.steps_done += 1;
        st.table.idle();
    }

    /// Runs the job to the end: every step leased out, checkpointed and
    /// committed, then the policy. Returns the policy digest.
    pub async fn drive(self: &Arc<Self>, mut manifest: Manifest) -> Result<String> {
        match self.drive_inner(&mut manifest).await {
            Ok(d) => Ok(d),
            Err(e) => {
                self.abort(&format!("{e:#}"));
                Err(e)
            }
        }
    }

    async fn drive_inner(self: &Arc<Self>, manifest: &mut Manifest) -> Result<String> {
        if let Some(d) = &manifest.policy_digest {
            self.lock().phase = Phase::Complete { digest: d.clone() };
            return Ok(d.clone());
        }
        let digest = with_model!(&self.model, ctx => self.drive_kind(Arc::clone(ctx), manifest).await?);
        self.lock().phase = Phase::Complete {
            digest: digest.clone(),
        };
        self.kick_leasers();
        Ok(digest)
    }

    /// The step loop of a kind-`P` job, written once: the committed steps
    /// read back (damaged ones left out, so they are trained again), every
    /// missing step trained from the later ones, leased out, checkpointed
    /// and committed, then the policy. Returns its digest.
    async fn drive_kind<P: StepKind>(
        self: &Arc<Self>,
        ctx: Arc<P>,
        manifest: &mut Manifest,
    ) -> Result<String> {
        let horizon = ctx.horizon();
        let mut steps = self.load(&ctx, manifest).await?;
        for k in (0..horizon).rev() {
            if steps.contains_key(&k) {
                continue;
            }
            if (k + 1..horizon).any(|t| !steps.contains_key(&t)) {
                bail!(
                    "manifest {} of job `{}` has step {k} missing a later step",
                    manifest.version,
                    self.name
                );
            }
            let done = self.recover(&*ctx, manifest, k).await?;
            let recovered = done.len() as u64;
            {
                let mut st = self.lock();
                ctx.set_step_inputs(&mut st, k, manifest, &steps);
                table_of::<P>(&mut st.table)?.start_step(k, &ctx.step_tasks(k), done);
                self.record_done(&mut st, k, recovered);
                st.phase = Phase::Running;
            }
            if recovered > 0 {
                tracing::info!(k, recovered, "resumed step from checkpoints");
            }
            self.run_step::<P>(manifest, k).await?;
            let results = table_of::<P>(&mut self.lock().table)?.take_fits();
            let (committed, hex) = self.commit_step(&ctx, k, results).await?;
            manifest.steps.insert(k, hex);
            manifest.in_progress = None;
            self.commit(manifest).await?;
            P::log_committed(k, &committed, manifest.version);
            self.step_done();
            steps.insert(k, committed);
        }
        let ctx2 = Arc::clone(&ctx);
        let (digest, bytes) = tokio::task::spawn_blocking(move || ctx2.policy(steps))
            .await
            .context("assembling the policy")??;
        let hex = self.store.put_blob(&bytes).await?;
        manifest.policy_blob = Some(hex);
        manifest.policy_digest = Some(digest.clone());
        self.commit(manifest).await?;
        Ok(digest)
    }

    /// The manifest's committed steps that are intact; a damaged one is
    /// left out, so it is trained again (bit for bit, same name). Only the
    /// lowest committed step's parts are read again (by the next step's
    /// workers, or for the policy), so only theirs are checked here.
    async fn load<P: StepKind>(&self, ctx: &Arc<P>, m: &Manifest) -> Result<BTreeMap<usize, P::Step>> {
        let horizon = ctx.horizon();
        let lowest = m.steps.keys().next().copied();
        let mut steps = BTreeMap::new();
        'steps: for (&k, hex) in &m.steps {
            if k >= horizon {
                bail!(
                    "manifest {} of job `{}` names step {k}, beyond the horizon {horizon}",
                    m.version,
                    self.name
                );
            }
            let Some(bytes) = self.step_blob(k, hex).await? else {
                continue;
            };
            let mut step = ctx
                .decode_step(k, &bytes)
                .with_context(|| format!("step {k} of job `{}` (blob {hex})", self.name))?;
            if Some(k) == lowest {
                let mut parts = Vec::new();
                for part in P::step_parts(&step) {
                    // A damaged part is recomputed with its step rather
                    // than failing every worker that reads it.
                    let Some(b) = self.step_blob(k, &part).await? else {
                        continue 'steps;
                    };
                    parts.push(b);
                }
                let ctx2 = Arc::clone(ctx);
                step = tokio::task::spawn_blocking(move || ctx2.with_parts(k, step, parts))
                    .await
                    .context("reading a step back")?
                    .with_context(|| format!("step {k} of job `{}`", self.name))?;
            }
            steps.insert(k, step);
        }
        Ok(steps)
    }

    /// Step `k` from its results (assembled off the RPC runtime): its parts
    /// stored, then its blob. Returns the step and the blob's name.
    async fn commit_step<P: StepKind>(
        &self,
        ctx: &Arc<P>,
        k: usize,
        results: BTreeMap<P::Task, P::Result>,
    ) -> Result<(P::Step, String)> {
        let ctx2 = Arc::clone(ctx);
        let c = tokio::task::spawn_blocking(move || ctx2.commit_step(k, results))
            .await
            .context("assembling the step")?
            .with_context(|| format!("assembling step {k}"))?;
        for part in &c.parts {
            self.store.put_blob(part).await?;
        }
        let hex = self.store.put_blob(&c.blob).await?;
        Ok((c.step, hex))
    }

    /// After the job ends, waits (up to `max`) until every live worker has
    /// been told, so workers exit cleanly instead of retrying a gone server.
    pub async fn linger(&self, max: Duration) {
        let t0 = Instant::now();
        while t0.elapsed() < max {
            {
                let mut st = self.lock();
                st.table.expire(Instant::now());
                let told = &st.told_over;
                if st.table.workers().iter().all(|(id, _, _)| told.contains(id)) {
                    return;
                }
            }
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
    }
}
