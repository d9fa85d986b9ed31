//! One training job on the coordinator: opening it in the store (new or
//! resumed), the step driver (lease table -> checkpoints -> step commits ->
//! the final policy), and the status it reports.
//!
//! The driver is the only writer of the job's manifests. Every commit is a
//! new manifest written with `PutMode::Create`; losing that race means
//! another coordinator is writing the same job, and the job stops rather
//! than interleave.

use crate::lease::{Counts, LeaseConfig, LeaseTable};
use anyhow::{anyhow, bail, Context, Result};
use std::collections::{BTreeMap, HashSet, VecDeque};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant};
use tandem::lasso::CellFit;
use tandem::policy::{config_hash, StepBlob, StepQ};
use tandem::store::{Manifest, PolicyStore, StepProgress, MANIFEST_SCHEMA};
use tandem::training::{FitBatch, FitRecord, TaskKey, TrainingContext};
use tandem::{Config, RollLibrary};
use tandem_proto::pb;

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
}

/// Stores the job inputs and finds or creates the job's manifest.
pub async fn open_job(
    store: &PolicyStore,
    job: &str,
    cfg: &Config,
    lib: &RollLibrary,
    mode: StartMode,
) -> Result<OpenedJob> {
    // Inputs first, so a manifest never names a blob that is not there.
    let config_blob = store.put_blob(cfg.to_toml().as_bytes()).await?;
    let roll_library_blob = store.put_blob(lib.to_csv().as_bytes()).await?;
    let latest = store.latest(job).await?;
    let same_inputs = |m: &Manifest| m.config_blob == config_blob && m.roll_library_blob == roll_library_blob;
    let manifest = match (latest, mode) {
        // Same inputs, already complete: nothing to do (re-running the
        // README's command is harmless).
        (Some(m), StartMode::New) if m.policy_digest.is_some() && same_inputs(&m) => m,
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
            config_blob,
            roll_library_blob,
            roll_library_hash: lib.content_hash(),
            steps: BTreeMap::new(),
            policy_blob: None,
            policy_digest: None,
            in_progress: None,
        },
    };
    Ok(OpenedJob {
        manifest,
        config: cfg.clone(),
        library: lib.clone(),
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
        let old = Config::from_toml_str(&String::from_utf8_lossy(&old), "stored config")?;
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

/// What the RPC handlers and the driver share.
pub struct JobState {
    pub table: LeaseTable,
    pub phase: Phase,
    /// Committed later steps for the step in progress: (k, blob), ascending.
    pub later: Vec<(usize, String)>,
    pub steps_done: usize,
    transitions_done: u64,
    rate: VecDeque<(Instant, u64)>,
    /// Workers told that the job is over.
    pub told_over: HashSet<u64>,
}

/// A job being served.
pub struct Job {
    pub name: String,
    pub store: PolicyStore,
    pub ctx: Arc<TrainingContext>,
    pub inputs: pb::JobInputs,
    pub opts: JobOptions,
    state: Mutex<JobState>,
    /// Wakes the driver when results arrive.
    pub wake: tokio::sync::Notify,
    transitions_total: u64,
    /// Transitions per task of each step.
    per_task: Vec<u64>,
}

impl Job {
    pub fn new(
        store: PolicyStore,
        opened: &OpenedJob,
        ctx: Arc<TrainingContext>,
        opts: JobOptions,
    ) -> Arc<Job> {
        let m = &opened.manifest;
        let horizon = ctx.config.timing.horizon;
        let per_task: Vec<u64> = (0..horizon)
            .map(|k| ctx.transitions(k) / ctx.tasks(k).len().max(1) as u64)
            .collect();
        let done: u64 = m.steps.keys().map(|&k| ctx.transitions(k)).sum();
        let inputs = pb::JobInputs {
            job: m.job.clone(),
            store_url: opts.store_url.clone(),
            config_blob: m.config_blob.clone(),
            roll_library_blob: m.roll_library_blob.clone(),
            roll_library_hash: m.roll_library_hash.clone(),
        };
        Arc::new(Job {
            name: m.job.clone(),
            store,
            transitions_total: (0..horizon).map(|k| ctx.transitions(k)).sum(),
            per_task,
            ctx,
            inputs,
            state: Mutex::new(JobState {
                table: LeaseTable::new(opts.lease.clone()),
                phase: Phase::Starting,
                later: Vec::new(),
                steps_done: m.steps.len(),
                transitions_done: done,
                rate: VecDeque::new(),
                told_over: HashSet::new(),
            }),
            opts,
            wake: tokio::sync::Notify::new(),
        })
    }

    /// The shared state; a poisoned lock means a handler panicked, and the
    /// table is still consistent (every mutation is one call), so go on.
    pub fn lock(&self) -> MutexGuard<'_, JobState> {
        self.state.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Counts finished tasks for throughput.
    pub fn record_done(&self, st: &mut JobState, k: usize, n: u64) {
        st.transitions_done += n * self.per_task.get(k).copied().unwrap_or(0);
    }

    pub fn status(&self) -> pb::StatusReply {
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
        let remaining = self.transitions_total.saturating_sub(done) as f64;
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
            .map(|(id, w, leases)| pb::WorkerInfo {
                worker_id: id,
                name: w.name.clone(),
                threads: w.threads,
                leases: leases as u32,
                tasks_done: w.tasks_done,
                last_seen_ms_ago: now.saturating_duration_since(w.last_seen).as_millis() as u64,
            })
            .collect::<Vec<_>>();
        let (state, digest, error) = match &st.phase {
            Phase::Starting => ("starting", String::new(), String::new()),
            Phase::Running if workers.is_empty() => ("waiting for workers", String::new(), String::new()),
            Phase::Running => ("running", String::new(), String::new()),
            Phase::Complete { digest } => ("complete", digest.clone(), String::new()),
            Phase::Failed { error } => ("failed", String::new(), error.clone()),
        };
        pb::StatusReply {
            job: self.name.clone(),
            state: state.into(),
            horizon: self.ctx.config.timing.horizon as u32,
            step: st.table.step().unwrap_or(0) as u32,
            steps_done: st.steps_done as u32,
            step_tasks: total,
            tasks_done: tdone,
            tasks_leased: leased,
            tasks_pending: pending,
            workers,
            transitions_per_s: tps,
            eta_s,
            policy_digest: digest,
            error,
            retries: st.table.retries(),
        }
    }

    pub fn transitions(&self) -> (u64, u64) {
        (self.lock().transitions_done, self.transitions_total)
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

    /// Saves fits finished since the last checkpoint as a blob plus a new
    /// manifest naming it.
    async fn checkpoint(&self, m: &mut Manifest, k: usize, fits: Vec<(TaskKey, CellFit)>) -> Result<()> {
        if fits.is_empty() {
            return Ok(());
        }
        let batch = FitBatch {
            k,
            fits: fits.iter().map(|(t, f)| FitRecord::new(*t, f)).collect(),
        };
        let hex = self.store.put_blob(&batch.to_bytes()?).await?;
        let p = m.in_progress.get_or_insert(StepProgress {
            k,
            checkpoints: Vec::new(),
        });
        p.checkpoints.push(hex);
        self.commit(m).await
    }

    /// Fits of step `k` saved in the manifest's checkpoints (resume).
    async fn recover(&self, m: &Manifest, k: usize) -> Result<BTreeMap<TaskKey, CellFit>> {
        let mut out = BTreeMap::new();
        let Some(p) = m.in_progress.as_ref().filter(|p| p.k == k) else {
            return Ok(out);
        };
        for hex in &p.checkpoints {
            let bytes = self.store.get_blob(hex).await?;
            let batch = FitBatch::from_bytes(&bytes).with_context(|| format!("checkpoint blob {hex}"))?;
            if batch.k != k {
                bail!("checkpoint blob {hex} is for step {}, not {k}", batch.k);
            }
            for r in &batch.fits {
                let f = r
                    .to_fit(&self.ctx, k)
                    .with_context(|| format!("checkpoint blob {hex}"))?;
                out.insert(r.key, f);
            }
        }
        Ok(out)
    }

    fn fail(&self, error: String) -> anyhow::Error {
        self.lock().phase = Phase::Failed { error: error.clone() };
        anyhow!(error)
    }

    /// Runs the job to the end: every step leased out, checkpointed and
    /// committed, then the policy. Returns the policy digest.
    pub async fn drive(self: &Arc<Self>, mut manifest: Manifest) -> Result<String> {
        match self.drive_inner(&mut manifest).await {
            Ok(d) => Ok(d),
            Err(e) => {
                let msg = format!("{e:#}");
                let mut st = self.lock();
                if !matches!(st.phase, Phase::Failed { .. }) {
                    st.phase = Phase::Failed { error: msg };
                }
                st.table.idle();
                Err(e)
            }
        }
    }

    async fn drive_inner(self: &Arc<Self>, manifest: &mut Manifest) -> Result<String> {
        let ctx = &self.ctx;
        let horizon = ctx.config.timing.horizon;
        let (n_rp, n_cells) = (ctx.roll_pairs().len(), ctx.n_cells());
        if let Some(d) = &manifest.policy_digest {
            self.lock().phase = Phase::Complete { digest: d.clone() };
            return Ok(d.clone());
        }
        let mut steps: BTreeMap<usize, StepBlob> = BTreeMap::new();
        for (&k, hex) in &manifest.steps {
            let bytes = self.store.get_blob(hex).await?;
            let b = StepBlob::from_bytes(&bytes, k, n_rp, n_cells)
                .with_context(|| format!("step {k} of job `{}` (blob {hex})", self.name))?;
            steps.insert(k, b);
        }
        for k in (0..horizon).rev() {
            if steps.contains_key(&k) {
                continue;
            }
            if (k + 1..horizon).any(|t| !manifest.steps.contains_key(&t)) {
                bail!(
                    "manifest {} of job `{}` has step {k} missing a later step",
                    manifest.version,
                    self.name
                );
            }
            let done = self.recover(manifest, k).await?;
            let recovered = done.len() as u64;
            {
                let mut st = self.lock();
                st.later = (k + 1..horizon)
                    .map(|t| (t, manifest.steps[&t].clone()))
                    .collect();
                st.table.start_step(k, &ctx.tasks(k), done);
                self.record_done(&mut st, k, recovered);
                st.phase = Phase::Running;
            }
            if recovered > 0 {
                tracing::info!(k, recovered, "resumed step from checkpoints");
            }
            let mut last_checkpoint = Instant::now();
            loop {
                // Wake on results or on the expiry tick, whichever first.
                let _ = tokio::time::timeout(Duration::from_millis(200), self.wake.notified()).await;
                let (complete, unsaved, failure) = {
                    let mut st = self.lock();
                    let expired = st.table.expire(Instant::now());
                    if expired > 0 {
                        tracing::warn!(k, expired, "leases expired; tasks go back to pending");
                    }
                    let complete = st.table.is_step_complete();
                    let due = complete || last_checkpoint.elapsed() >= self.opts.checkpoint_interval;
                    let failure = st.table.failure().map(String::from);
                    let unsaved = if due || failure.is_some() {
                        st.table.take_unsaved()
                    } else {
                        Vec::new()
                    };
                    (complete, unsaved, failure)
                };
                if let Some(f) = failure {
                    // Keep the progress, then stop.
                    self.checkpoint(manifest, k, unsaved).await?;
                    return Err(self.fail(format!(
                        "step {k}: {f}; finished tasks are checkpointed, fix the cause and --resume"
                    )));
                }
                if complete {
                    break;
                }
                if !unsaved.is_empty() {
                    self.checkpoint(manifest, k, unsaved).await?;
                    last_checkpoint = Instant::now();
                }
            }
            let fits = self.lock().table.fits();
            let ctx2 = Arc::clone(ctx);
            let (q, summary) = tokio::task::spawn_blocking(move || ctx2.assemble(k, &fits))
                .await
                .context("assembling the step")?;
            let blob = StepBlob { q, summary };
            let hex = self.store.put_blob(&blob.to_bytes()?).await?;
            manifest.steps.insert(k, hex);
            manifest.in_progress = None;
            self.commit(manifest).await?;
            let s = &blob.summary;
            tracing::info!(
                k,
                fits = s.fits,
                mean_r2 = s.mean_r2,
                min_r2 = s.min_r2,
                mean_nnz = s.mean_nnz,
                resid_sd = s.mean_resid_sd,
                manifest = manifest.version,
                "step committed"
            );
            {
                let mut st = self.lock();
                st.steps_done += 1;
                st.table.idle();
            }
            steps.insert(k, blob);
        }
        let (qs, summaries): (Vec<StepQ>, Vec<_>) = steps.into_values().map(|b| (b.q, b.summary)).unzip();
        let ctx2 = Arc::clone(ctx);
        let policy = tokio::task::spawn_blocking(move || ctx2.policy(qs, summaries))
            .await
            .context("assembling the policy")?;
        let digest = policy.digest();
        let hex = self.store.put_blob(&policy.to_bytes()?).await?;
        manifest.policy_blob = Some(hex);
        manifest.policy_digest = Some(digest.clone());
        self.commit(manifest).await?;
        self.lock().phase = Phase::Complete {
            digest: digest.clone(),
        };
        Ok(digest)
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
                if st.table.workers().all(|(id, _, _)| told.contains(&id)) {
                    return;
                }
            }
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
    }
}
