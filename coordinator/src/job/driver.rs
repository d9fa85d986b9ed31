//! The step driver: a job being served ([`Job`]), its shared state, and
//! the step loop written once over [`StepKind`] (lease table ->
//! checkpoints -> step commits -> the final policy).

use super::context::with_context;
use super::context::{table_of, JobContext, StepKind, Table};
use super::inputs::JobInputs;
use super::open::OpenedJob;
use super::status::Phase;
use crate::lease::LeaseConfig;
use anyhow::{anyhow, bail, Context, Result};
use std::collections::{BTreeMap, HashSet, VecDeque};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant};
use tandem::store::job_lease::{JobLease, JobLeaseError};
use tandem::store::{Manifest, PolicyStore, StepProgress, MANIFEST_SCHEMA};
use tandem_proto::{WireProblem, MAX_RESULT_BYTES};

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
    pub(super) transitions_done: u64,
    pub(super) rate: VecDeque<(Instant, u64)>,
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
    /// What the job trains: its kind and the context its tasks run in.
    pub context: JobContext,
    pub inputs: JobInputs,
    /// Most tasks in one lease, so that their results stay within
    /// `MAX_RESULT_BYTES` (binding for uncoordinated chunks; at least 1,
    /// see `JobContext::uncoordinated`).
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
    pub(super) step_work: Vec<u64>,
    /// This coordinator's hold on the job (None for a complete job).
    lease: tokio::sync::Mutex<Option<JobLease>>,
    /// The digest the repaired policy of a complete job must have.
    expected_digest: Option<String>,
}

impl Job {
    pub fn new(store: PolicyStore, opened: &OpenedJob, context: JobContext, opts: JobOptions) -> Arc<Job> {
        let m = &opened.manifest;
        let horizon = context.horizon();
        let work: Vec<(u64, u64)> = (0..horizon).map(|k| context.step_work(k)).collect();
        let per_task: Vec<u64> = work.iter().map(|&(w, n)| w / n.max(1)).collect();
        let done: u64 = m.steps.keys().filter_map(|&k| work.get(k)).map(|w| w.0).sum();
        let kind = context.kind();
        let max_tasks_per_lease =
            with_context!(&context, c => (MAX_RESULT_BYTES / c.max_payload_bytes().max(1)).max(1));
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
            context,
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
            expected_digest: opened.expected_digest.clone(),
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

    async fn commit(&self, m: &mut Manifest) -> Result<()> {
        m.version += 1;
        // This build's fields (`sizes`) under this build's schema, also
        // when it continues an older build's job.
        m.schema = MANIFEST_SCHEMA;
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
        m.record_size(&hex, bytes.len());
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
            // A damaged checkpoint costs its tasks, computed again (pure
            // functions: the same results), not the job.
            let bytes = match self.store.get_blob_sized(hex, m.size_of(hex)).await {
                Ok(b) => b,
                Err(e) if e.is_damage() => {
                    tracing::warn!(k, error = %e, "a checkpoint is unreadable; its tasks are computed again");
                    continue;
                }
                Err(e) => return Err(e.into()),
            };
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
    async fn step_blob(&self, k: usize, hex: &str, m: &Manifest) -> Result<Option<Vec<u8>>> {
        match self.store.get_blob_sized(hex, m.size_of(hex)).await {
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
        let digest = with_context!(&self.context, ctx => self.drive_kind(Arc::clone(ctx), manifest).await?);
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
            let (committed, hex) = self.commit_step(&ctx, k, results, manifest).await?;
            manifest.steps.insert(k, hex);
            if let Some(p) = manifest.in_progress.take() {
                for c in &p.checkpoints {
                    manifest.sizes.remove(c);
                }
            }
            self.commit(manifest).await?;
            P::log_committed(k, &committed, manifest.version);
            self.step_done();
            steps.insert(k, committed);
        }
        let ctx2 = Arc::clone(&ctx);
        let (digest, bytes) = tokio::task::spawn_blocking(move || ctx2.policy(steps))
            .await
            .context("assembling the policy")??;
        // A repair of a complete job must give back the digest it had
        // (tasks are pure functions): anything else is committed nowhere.
        if let Some(expected) = self.expected_digest.as_ref().filter(|e| **e != digest) {
            bail!(
                "job `{}`: the repaired policy has digest {digest}, not the {expected} the job had; nothing committed",
                self.name
            );
        }
        let hex = self.store.put_blob(&bytes).await?;
        manifest.record_size(&hex, bytes.len());
        manifest.policy_blob = Some(hex);
        manifest.policy_digest = Some(digest.clone());
        self.commit(manifest).await?;
        Ok(digest)
    }

    /// The manifest's committed steps that are intact, with their parts; a
    /// damaged one (its blob or a part) is left out, so it is trained again
    /// (bit for bit, same names). The lowest committed step's parts are
    /// kept (the next step's workers or the policy read them); the others'
    /// are only checked, so that what `store verify` reports as damaged is
    /// what a resume repairs.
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
            let Some(bytes) = self.step_blob(k, hex, m).await? else {
                continue;
            };
            let mut step = ctx
                .decode_step(k, &bytes)
                .with_context(|| format!("step {k} of job `{}` (blob {hex})", self.name))?;
            let mut parts = Vec::new();
            for part in P::step_parts(&step) {
                // A damaged part is recomputed with its step rather
                // than failing every worker that reads it.
                let Some(b) = self.step_blob(k, &part, m).await? else {
                    continue 'steps;
                };
                if Some(k) == lowest {
                    parts.push(b);
                }
            }
            if Some(k) == lowest {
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
        m: &mut Manifest,
    ) -> Result<(P::Step, String)> {
        let ctx2 = Arc::clone(ctx);
        let c = tokio::task::spawn_blocking(move || ctx2.commit_step(k, results))
            .await
            .context("assembling the step")?
            .with_context(|| format!("assembling step {k}"))?;
        for part in &c.parts {
            let hex = self.store.put_blob(part).await?;
            m.record_size(&hex, part.len());
        }
        let hex = self.store.put_blob(&c.blob).await?;
        m.record_size(&hex, c.blob.len());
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
