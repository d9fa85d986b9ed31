//! The Tandem worker: registers with a coordinator, leases batches of
//! tasks, runs them on its own rayon pool, heartbeats while it works and
//! submits one result (or classified failure) per task.
//!
//! A worker serves either kind of job (the coordinator's `JobInputs` say
//! which): the coordinated policy's cell tasks, or the uncoordinated
//! baseline's grid chunks (SPEC 7), which need the `V_{k+1}` table of
//! their altitude.
//!
//! Everything a task needs comes from the policy store by content hash
//! (job inputs, later policy steps, value tables) and is cached, so a worker holds no
//! state the coordinator depends on: killing one at any moment loses at
//! most its current leases, which the coordinator leases again.
//!
//! The tokio runtime only talks (RPCs, heartbeats, store reads); the CPU
//! work runs on rayon through `spawn_blocking`.

use anyhow::{anyhow, bail, Context, Result};
use rayon::prelude::*;
use std::collections::HashMap;
use std::future::Future;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};
use tandem::decoupled::DecoupledValues;
use tandem::regress::lasso::LassoWorkspace;
use tandem::rmc::policy::{StepBlob, StepQ};
use tandem::rmc::training::{TaskKey, TrainingContext};
use tandem::store::{JobKind, PolicyStore, StoreError};
use tandem::uncoordinated::{NextTables, UncoordinatedContext, UncoordinatedTask, ValueTable};
use tandem::{Config, RollLibrary};
use tandem_proto::{pb, Client, TaskId, WireProblem, MAX_RESULT_BYTES, PROTOCOL_VERSION};
use tokio::sync::watch;
use tonic::transport::Endpoint;
use tonic::Code;

/// One task's result or classified failure, with its attempt.
type Outcome<K, R> = (K, u32, Result<R, (pb::FailureKind, String)>);

/// Test-only fault injection (the end-to-end fault tests drive real
/// processes with these; nothing else should set them).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Chaos {
    #[default]
    None,
    /// Report the first task of the first lease as a retryable failure.
    FailOnce,
    /// After the first lease is granted, stop heartbeating and never
    /// submit (a hung process that still holds its connection).
    Hang,
    /// Submit a result with a wrong number of coefficients (or, for a
    /// chunk, values) once.
    Malformed,
}

impl std::str::FromStr for Chaos {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "" | "none" => Ok(Chaos::None),
            "fail-once" => Ok(Chaos::FailOnce),
            "hang" => Ok(Chaos::Hang),
            "malformed" => Ok(Chaos::Malformed),
            _ => Err(format!(
                "unknown chaos mode `{s}` (none, fail-once, hang, malformed)"
            )),
        }
    }
}

/// How the worker reaches the store.
#[derive(Clone)]
pub enum StoreChoice {
    /// Open the URL the coordinator names (or this override).
    Url(Option<String>),
    /// An already open handle (in-process workers share the coordinator's).
    Handle(PolicyStore),
}

#[derive(Clone)]
pub struct WorkerOptions {
    /// `http://host:port` or `https://host:port`.
    pub coordinator: String,
    pub token: String,
    pub threads: usize,
    pub name: String,
    pub store: StoreChoice,
    /// PEM CA certificate to trust for an `https://` coordinator.
    pub ca_cert: Option<Vec<u8>>,
    /// Tasks asked for per lease [default: sized for about 150 ms of work].
    pub max_tasks: Option<u32>,
    /// Give up when the coordinator is unreachable this long.
    pub give_up_after: Duration,
    pub chaos: Chaos,
    /// Test-only pacing: every task also sleeps this long on its pool
    /// thread, so the end-to-end fault scenarios see steps that last
    /// seconds whatever the speed of the code (zero otherwise).
    pub task_delay: Duration,
}

/// How a worker run ended.
#[derive(Debug, Clone, PartialEq)]
pub enum Exit {
    /// The job completed with this policy digest.
    Complete(String),
    /// The job failed on the coordinator.
    JobFailed(String),
    /// Asked to stop (SIGTERM); current work was finished or handed back.
    Shutdown,
}

/// What a job's tasks run in.
#[derive(Clone)]
enum JobModel {
    Cells(Arc<TrainingContext>),
    Chunks(Arc<UncoordinatedContext>),
}

/// A job's context, built once per (kind, config, roll library) and reused.
struct JobCache {
    key: (JobKind, String, String),
    model: JobModel,
    /// Decoded later steps by blob hash.
    steps: HashMap<String, Arc<StepQ>>,
    /// The `Q_{k+1..}` slice of the step being worked on.
    later: Option<(usize, Vec<String>, Arc<Vec<StepQ>>)>,
    /// Uncoordinated: decoded `V_{k+1}` tables by blob hash (`terminal/<a>`
    /// for the computed `V_K`); only the current step's are kept (a paper
    /// table is ~85 MB).
    tables: HashMap<String, Arc<ValueTable>>,
}

pub struct Worker {
    opts: WorkerOptions,
    pool: Arc<rayon::ThreadPool>,
    cache: Option<JobCache>,
    chaos_used: bool,
    hung: bool,
}

impl Worker {
    pub fn new(opts: WorkerOptions) -> Result<Self> {
        tandem_proto::install_crypto();
        // A malformed URL is final, not a coordinator that is not up yet.
        let url = &opts.coordinator;
        if !(url.starts_with("http://") || url.starts_with("https://")) {
            bail!("--coordinator {url}: must be an http:// or https:// URL");
        }
        Endpoint::from_shared(url.clone())
            .map_err(|e| anyhow!("--coordinator {url}: not a valid URL: {e}"))?;
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(opts.threads.max(1))
            .thread_name(|i| format!("tandem-worker-{i}"))
            .build()
            .context("cannot start the worker threads")?;
        Ok(Worker {
            opts,
            pool: Arc::new(pool),
            cache: None,
            chaos_used: false,
            hung: false,
        })
    }

    async fn connect(&self) -> Result<Client> {
        let o = &self.opts;
        Ok(tandem_proto::connect(&o.coordinator, o.ca_cert.as_deref(), &o.token).await?)
    }

    /// Connects and registers, retrying while the coordinator is not
    /// reachable (it may start after the worker, or restart on a resume).
    async fn register(
        &self,
        stop: &mut watch::Receiver<bool>,
    ) -> Result<Option<(Client, pb::RegisterReply)>> {
        let t0 = Instant::now();
        let mut delay = Duration::from_millis(100);
        loop {
            if *stop.borrow() {
                return Ok(None);
            }
            let attempt = async {
                let mut c = self.connect().await?;
                let r = c
                    .register(pb::RegisterRequest {
                        protocol_version: PROTOCOL_VERSION,
                        name: self.opts.name.clone(),
                        threads: self.opts.threads as u32,
                    })
                    .await?
                    .into_inner();
                Ok::<_, anyhow::Error>((c, r))
            };
            match attempt.await {
                Ok(v) => return Ok(Some(v)),
                Err(e) => {
                    // Refusals are final: retrying cannot fix a token or a version.
                    if let Some(s) = e.downcast_ref::<tonic::Status>() {
                        if matches!(
                            s.code(),
                            Code::Unauthenticated | Code::FailedPrecondition | Code::PermissionDenied
                        ) {
                            bail!(
                                "coordinator {} refused this worker: {}",
                                self.opts.coordinator,
                                s.message()
                            );
                        }
                    }
                    if t0.elapsed() > self.opts.give_up_after {
                        return Err(e.context(format!(
                            "coordinator {} unreachable for {:.0} s",
                            self.opts.coordinator,
                            t0.elapsed().as_secs_f64()
                        )));
                    }
                    tracing::debug!(error = %format!("{e:#}"), "coordinator not reachable yet");
                }
            }
            tokio::select! {
                _ = tokio::time::sleep(delay) => {}
                _ = stop.changed() => {}
            }
            delay = (delay * 2).min(Duration::from_secs(2));
        }
    }

    async fn store(&self, inputs: &pb::JobInputs) -> Result<PolicyStore> {
        match &self.opts.store {
            StoreChoice::Handle(s) => Ok(s.clone()),
            StoreChoice::Url(over) => {
                let url = over.clone().unwrap_or_else(|| inputs.store_url.clone());
                if url == "memory://" {
                    bail!("the coordinator's store is memory://, which a separate worker process cannot reach; give the workers a shared store (--store)");
                }
                // Read-only: a mistyped directory must not become a new,
                // empty store.
                PolicyStore::open_existing(&url).map_err(|e| match e {
                    StoreError::Open { msg, .. } => anyhow!("{}: {msg}", self.store_name(&url)),
                    e => anyhow!("{}: {e}", self.store_name(&url)),
                })
            }
        }
    }

    /// How errors name the store: the `--store` override, or the
    /// coordinator's URL as this worker opened it.
    fn store_name(&self, url: &str) -> String {
        match &self.opts.store {
            StoreChoice::Url(Some(_)) => format!("the worker's --store {url}"),
            _ => format!("the coordinator's store {url}"),
        }
    }

    /// A job input blob, with one sentence for the errors a wrong store
    /// gives (the blob is absent): its hash, what it is, which store.
    async fn input_blob(
        &self,
        store: &PolicyStore,
        inputs: &pb::JobInputs,
        hex: &str,
        what: &str,
    ) -> Result<Vec<u8>> {
        let url = store.url();
        store.get_blob(hex).await.map_err(|e| match &e {
            StoreError::Object {
                source: object_store::Error::NotFound { .. },
                ..
            } => {
                let hint = match &self.opts.store {
                    StoreChoice::Url(Some(_)) => format!(
                        "the worker's store is not the coordinator's ({})",
                        inputs.store_url
                    ),
                    _ => "this worker does not see the coordinator's store there; give it the \
                          same store as it reaches it with --store"
                        .to_string(),
                };
                anyhow!(
                    "{} has no blob {hex} (the job's {what}): {hint}",
                    self.store_name(url)
                )
            }
            // StoreError's Display already holds its cause: no chain.
            _ => anyhow!(
                "{}: reading the job's {what} (blob {hex}): {e}",
                self.store_name(url)
            ),
        })
    }

    /// The job context for these inputs, built once.
    async fn context(&mut self, store: &PolicyStore, inputs: &pb::JobInputs) -> Result<JobModel> {
        let kind = inputs.job_kind()?;
        let key = (kind, inputs.config_blob.clone(), inputs.roll_library_blob.clone());
        if let Some(c) = &self.cache {
            if c.key == key {
                return Ok(c.model.clone());
            }
        }
        let cfg_bytes = self
            .input_blob(store, inputs, &inputs.config_blob, "config")
            .await?;
        let lib_bytes = self
            .input_blob(store, inputs, &inputs.roll_library_blob, "roll library")
            .await?;
        let cfg = Config::from_toml_bytes(cfg_bytes, &format!("config blob {}", inputs.config_blob))?;
        let lib = RollLibrary::from_csv_bytes(
            lib_bytes,
            &format!("roll library blob {}", inputs.roll_library_blob),
            &cfg,
        )?;
        if lib.content_hash() != inputs.roll_library_hash {
            bail!(
                "roll library blob {} hashes to {}, not the job's {}",
                inputs.roll_library_blob,
                lib.content_hash(),
                inputs.roll_library_hash
            );
        }
        // Decoupled-value feature tables (SPEC 6.1), a job input named by
        // content in the config.
        let decoupled = match cfg.regression.decoupled_blob() {
            Some(hex) => {
                let bytes = self
                    .input_blob(store, inputs, hex, "decoupled-value tables")
                    .await?;
                let d = DecoupledValues::from_bytes(&bytes)
                    .with_context(|| format!("decoupled-value tables blob {hex}"))?;
                Some(Arc::new(d))
            }
            None => None,
        };
        let pool = Arc::clone(&self.pool);
        let t0 = Instant::now();
        let model = tokio::task::spawn_blocking(move || {
            pool.install(|| match kind {
                JobKind::Coordinated => TrainingContext::with_decoupled(&cfg, &lib, decoupled)
                    .map(|c| JobModel::Cells(Arc::new(c)))
                    .map_err(anyhow::Error::from),
                JobKind::Uncoordinated => UncoordinatedContext::new(&cfg, &lib)
                    .map(|c| JobModel::Chunks(Arc::new(c)))
                    .map_err(anyhow::Error::from),
            })
        })
        .await
        .context("building the job context")??;
        tracing::info!(
            secs = t0.elapsed().as_secs_f64(),
            job = inputs.job,
            %kind,
            "job context built"
        );
        self.cache = Some(JobCache {
            key,
            model: model.clone(),
            steps: HashMap::new(),
            later: None,
            tables: HashMap::new(),
        });
        Ok(model)
    }

    /// `Q_{k+1..K-1}` for a lease, from cache or store.
    async fn later(
        &mut self,
        store: &PolicyStore,
        ctx: &TrainingContext,
        lease: &pb::Lease,
    ) -> Result<Arc<Vec<StepQ>>> {
        let k = lease.k as usize;
        let hexes: Vec<String> = lease.later.iter().map(|l| l.blob.clone()).collect();
        let Some(cache) = self.cache.as_mut() else {
            bail!("internal: no job context");
        };
        if let Some((ck, ch, v)) = &cache.later {
            if *ck == k && *ch == hexes {
                return Ok(Arc::clone(v));
            }
        }
        let (n_rp, n_cells) = (ctx.roll_pairs().len(), ctx.n_cells());
        let mut out = Vec::with_capacity(lease.later.len());
        for (i, l) in lease.later.iter().enumerate() {
            if l.k as usize != k + 1 + i {
                bail!("lease names later steps out of order (step {} at place {i})", l.k);
            }
            let q = match cache.steps.get(&l.blob) {
                Some(q) => Arc::clone(q),
                None => {
                    let bytes = store.get_blob(&l.blob).await?;
                    let b = StepBlob::from_bytes(&bytes, l.k as usize, n_rp, n_cells)
                        .with_context(|| format!("step {} blob {}", l.k, l.blob))?;
                    let q = Arc::new(b.q);
                    cache.steps.insert(l.blob.clone(), Arc::clone(&q));
                    q
                }
            };
            out.push((*q).clone());
        }
        // Steps no longer named are not needed again (the pass moves down).
        cache.steps.retain(|h, _| hexes.contains(h));
        let v = Arc::new(out);
        cache.later = Some((k, hexes, Arc::clone(&v)));
        Ok(v)
    }

    /// The `V_{k+1}` tables a chunk lease needs, by altitude index: from
    /// cache, the store (verified, checked against the grid) or, for
    /// `k + 1 = K`, computed.
    async fn tables(
        &mut self,
        store: &PolicyStore,
        ctx: &Arc<UncoordinatedContext>,
        lease: &pb::Lease,
        altitudes: &[usize],
    ) -> Result<HashMap<usize, Arc<ValueTable>>> {
        let k = lease.k as usize;
        if k >= ctx.horizon {
            bail!("lease for step {k}, beyond the horizon {}", ctx.horizon);
        }
        let Some(cache) = self.cache.as_mut() else {
            bail!("internal: no job context");
        };
        let mut out = HashMap::new();
        if k + 1 == ctx.horizon {
            for &a in altitudes {
                let name = format!("terminal/{a}");
                let t = match cache.tables.get(&name) {
                    Some(t) => Arc::clone(t),
                    None => {
                        let t = Arc::new(ctx.terminal(a)?);
                        cache.tables.insert(name, Arc::clone(&t));
                        t
                    }
                };
                out.insert(a, t);
            }
        } else {
            for r in &lease.next_tables {
                let a = r.altitude as usize;
                if r.k as usize != k + 1 || a >= 2 {
                    bail!(
                        "lease for step {k} names table V_{} of altitude index {a}; it needs V_{} of altitude 0 or 1",
                        r.k,
                        k + 1
                    );
                }
                let t = match cache.tables.get(&r.blob) {
                    Some(t) => Arc::clone(t),
                    None => {
                        let bytes = store.get_blob(&r.blob).await?;
                        let ctx2 = Arc::clone(ctx);
                        let t = tokio::task::spawn_blocking(move || ctx2.decode_table(&bytes, a, k + 1))
                            .await
                            .context("decoding a value table")?
                            .with_context(|| format!("V_{} table blob {}", k + 1, r.blob))?;
                        let t = Arc::new(t);
                        cache.tables.insert(r.blob.clone(), Arc::clone(&t));
                        t
                    }
                };
                out.insert(a, t);
            }
        }
        // The pass moves down: tables of later steps are not needed again.
        cache.tables.retain(|_, t| t.k == k + 1);
        Ok(out)
    }

    /// Runs until the job ends or `stop` turns true.
    ///
    /// The loop is pipelined: while the rayon pool computes lease `n`, the
    /// runtime submits lease `n - 1`'s results and asks for lease `n + 1`,
    /// so the pool never waits on a round trip (measured before: one
    /// thread idle 1 ms in every 5 on quick, and stalled 41 ms a lease
    /// without TCP_NODELAY). At most two leases are held at once.
    pub async fn run(&mut self, mut stop: watch::Receiver<bool>) -> Result<Exit> {
        loop {
            let Some((client, reg)) = self.register(&mut stop).await? else {
                return Ok(Exit::Shutdown);
            };
            let inputs = reg
                .inputs
                .as_ref()
                .ok_or_else(|| anyhow!("coordinator sent no job inputs"))?;
            tracing::info!(worker_id = reg.worker_id, job = inputs.job, "registered");
            let store = self.store(inputs).await?;
            // The job's kind is matched here, once per registration.
            let end = match self.context(&store, inputs).await? {
                JobModel::Cells(ctx) => self.session(&ctx, &client, &reg, &store, &mut stop).await?,
                JobModel::Chunks(ctx) => self.session(&ctx, &client, &reg, &store, &mut stop).await?,
            };
            if let Some(exit) = end {
                return Ok(exit);
            }
        }
    }

    /// One registration's lease loop for a job of kind `P`: `None` when
    /// the coordinator was lost (register again).
    async fn session<P: LeaseKind>(
        &mut self,
        ctx: &Arc<P>,
        client: &Client,
        reg: &pb::RegisterReply,
        store: &PolicyStore,
        stop: &mut watch::Receiver<bool>,
    ) -> Result<Option<Exit>> {
        let worker_id = reg.worker_id;
        let hb = Duration::from_millis(reg.heartbeat_interval_ms.clamp(50, 60_000) as u64);
        let mut sizer = LeaseSizer::new(self.opts.max_tasks, self.opts.threads);
        let held = Held::default();
        let heartbeats = AbortOnDrop(spawn_heartbeats(client.clone(), worker_id, hb, held.clone()));
        let mut ask = LeaseAsk {
            client: client.clone(),
            worker_id,
            max_tasks: sizer.tasks(),
        };
        // A granted lease not yet started, and the submission in flight.
        let mut next: Option<pb::Lease> = None;
        let mut submitting: Option<tokio::task::JoinHandle<Result<()>>> = None;
        loop {
            let lease = match next.take() {
                Some(l) => l,
                None => {
                    // Nothing prefetched: settle the last submission first
                    // (its results may be what completes the step).
                    if let Some(h) = submitting.take() {
                        if let Some(lost) = settle(h).await? {
                            tracing::warn!(error = lost, "lost the coordinator; registering again");
                            return Ok(None);
                        }
                    }
                    if *stop.borrow() {
                        return Ok(Some(Exit::Shutdown));
                    }
                    match ask.lease().await? {
                        Reply::Lease(l) => l,
                        Reply::Done(exit) => return Ok(Some(exit)),
                        Reply::Lost(e) => {
                            tracing::warn!(error = e, "lost the coordinator; registering again");
                            return Ok(None);
                        }
                        Reply::Wait(d) => {
                            tokio::select! {
                                _ = tokio::time::sleep(d) => {}
                                _ = stop.changed() => {}
                            }
                            continue;
                        }
                    }
                }
            };
            if self.opts.chaos == Chaos::Hang {
                tracing::warn!("chaos: hanging with a lease");
                self.hung = true;
                heartbeats.0.abort();
                std::future::pending::<()>().await;
            }
            let lost = Arc::new(AtomicBool::new(false));
            lock(&held).insert(lease.lease_id, Arc::clone(&lost));
            // Compute this lease; meanwhile finish the previous
            // submission and, unless stopping, ask for the next lease.
            let prev = submitting.take();
            let prefetch = !*stop.borrow();
            let t0 = Instant::now();
            let (submitted, (prev, reply)) = tokio::join!(
                async {
                    let r = self.compute(store, ctx, &lease, &lost).await;
                    sizer.observe(lease.tasks.len(), t0.elapsed());
                    // Submit at once, not after the prefetch: near a
                    // step's end the prefetch long-polls until these
                    // very results complete the step.
                    match r {
                        Ok(requests) => Ok(tokio::spawn(submit(
                            client.clone(),
                            worker_id,
                            (lease.lease_id, lease.k),
                            requests,
                            Arc::clone(&lost),
                            held.clone(),
                        ))),
                        Err(e) => {
                            lock(&held).remove(&lease.lease_id);
                            Err(e)
                        }
                    }
                },
                async {
                    let prev = match prev {
                        Some(h) => Some(settle(h).await),
                        None => None,
                    };
                    let reply = if prefetch { Some(ask.lease().await) } else { None };
                    (prev, reply)
                }
            );
            submitting = Some(submitted?);
            if let Some(p) = prev {
                if let Some(e) = p? {
                    tracing::warn!(error = e, "lost the coordinator; registering again");
                    return Ok(None);
                }
            }
            ask.max_tasks = sizer.tasks();
            match reply.transpose()? {
                None => {}
                Some(Reply::Lease(l)) => next = Some(l),
                Some(Reply::Wait(_)) => {}
                Some(Reply::Done(exit)) => {
                    if let Some(h) = submitting.take() {
                        let _ = settle(h).await;
                    }
                    return Ok(Some(exit));
                }
                Some(Reply::Lost(e)) => {
                    if let Some(h) = submitting.take() {
                        let _ = settle(h).await;
                    }
                    tracing::warn!(error = e, "lost the coordinator; registering again");
                    return Ok(None);
                }
            }
        }
    }

    /// One lease's results (or classified failures), computed on the pool,
    /// as submissions of at most `MAX_RESULT_BYTES` of results each (the
    /// coordinator already caps a chunk lease at that; splitting keeps the
    /// limit whatever it grants).
    async fn compute<P: LeaseKind>(
        &mut self,
        store: &PolicyStore,
        ctx: &Arc<P>,
        lease: &pb::Lease,
        lost: &Arc<AtomicBool>,
    ) -> Result<Vec<pb::SubmitRequest>> {
        let t0 = Instant::now();
        let tasks = lease
            .tasks
            .iter()
            .map(|t| Ok((P::task(t.task_id(), "tasks.id")?, t.attempt)))
            .collect::<Result<Vec<_>, tandem_proto::ConvertError>>()?;
        let results = match P::later(self, store, ctx, lease, &tasks).await {
            // The store being unreachable is transient: hand the tasks back.
            Err(e) => retryable(&tasks, &format!("{e:#}")),
            Ok(later) => {
                let ctx = Arc::clone(ctx);
                // Every task error is a property of the task's inputs (a
                // fit that does not converge, a task outside the job):
                // retrying the same pure function gives the same error,
                // so the coordinator bounds these. Transient trouble
                // (store reads) is classified retryable above.
                self.run_tasks(&tasks, lost, move |ws, t| {
                    ctx.run_task(ws, &later, t)
                        .map_err(|e| (pb::FailureKind::Deterministic, e.to_string()))
                })
                .await
            }
        };
        let mut out = vec![pb::SubmitRequest::default()];
        let mut bytes = 0usize;
        for item in self.outcomes_to_send(results, P::task_id, P::malform) {
            let n = item.as_ref().map_or(0, |(rec, _)| P::payload_bytes(rec));
            if bytes > 0 && bytes + n > MAX_RESULT_BYTES {
                out.push(pb::SubmitRequest::default());
                bytes = 0;
            }
            bytes += n;
            if let Some(req) = out.last_mut() {
                match item {
                    Ok((rec, a)) => P::push(req, &rec, a),
                    Err(f) => req.failures.push(f),
                }
            }
        }
        tracing::debug!(
            k = lease.k,
            lease = lease.lease_id,
            tasks = lease.tasks.len(),
            ms = t0.elapsed().as_secs_f64() * 1e3,
            "computed"
        );
        Ok(out)
    }

    /// The chaos to apply to the first result of a lease, once per process.
    fn chaos_now(&mut self) -> Chaos {
        match self.opts.chaos {
            c @ (Chaos::FailOnce | Chaos::Malformed) if !self.chaos_used => {
                self.chaos_used = true;
                c
            }
            _ => Chaos::None,
        }
    }

    /// Runs a lease's tasks on the pool, each with `run` (given a fit
    /// workspace, which grid chunks leave unused): what both kinds share.
    /// Tasks of a lease the coordinator took back are skipped, the test
    /// pause applies, and a panic fails every task deterministically.
    async fn run_tasks<K, R>(
        &self,
        tasks: &[(K, u32)],
        lost: &Arc<AtomicBool>,
        run: impl Fn(&mut LassoWorkspace, K) -> Result<R, (pb::FailureKind, String)> + Send + Sync + 'static,
    ) -> Vec<Outcome<K, R>>
    where
        K: Copy + Send + Sync + 'static,
        R: Send + 'static,
    {
        let lost2 = Arc::clone(lost);
        let tasks2 = tasks.to_vec();
        let delay = self.opts.task_delay;
        let computed = on_pool(&self.pool, move || {
            tasks2
                .par_iter()
                .map_init(LassoWorkspace::default, |ws, &(t, a)| {
                    if lost2.load(Ordering::Relaxed) {
                        return (t, a, None);
                    }
                    pace(delay);
                    (t, a, Some(run(ws, t)))
                })
                .collect::<Vec<_>>()
        })
        .await;
        match computed {
            Ok(v) => v.into_iter().filter_map(|(t, a, r)| Some((t, a, r?))).collect(),
            Err(e) => panicked(tasks, &e),
        }
    }

    /// A lease's outcomes as what to send: a result with its attempt, or a
    /// failure. This process's chaos applies to the first success (a
    /// reported failure, or the result broken by `malform`).
    fn outcomes_to_send<K: Copy, R>(
        &mut self,
        results: Vec<Outcome<K, R>>,
        id: impl Fn(K) -> TaskId,
        malform: impl Fn(&mut R),
    ) -> Vec<Result<(R, u32), pb::TaskFailure>> {
        let mut out = Vec::with_capacity(results.len());
        for (i, (t, a, r)) in results.into_iter().enumerate() {
            let chaos = if i == 0 && r.is_ok() {
                self.chaos_now()
            } else {
                Chaos::None
            };
            out.push(match (r, chaos) {
                (Ok(_), Chaos::FailOnce) => Err(chaos_failure(id(t), a)),
                (Ok(mut res), c) => {
                    if c == Chaos::Malformed {
                        tracing::warn!("chaos: sending a malformed result");
                        malform(&mut res);
                    }
                    Ok((res, a))
                }
                (Err((kind, message)), _) => Err(pb::TaskFailure::new(id(t), a, kind, message)),
            });
        }
        out
    }
}

/// A job kind as a worker runs it: the library's problem with its wire
/// form, and what a lease's tasks read of the later steps (from the
/// worker's caches or the store).
trait LeaseKind: WireProblem {
    fn later<'a>(
        w: &'a mut Worker,
        store: &'a PolicyStore,
        ctx: &'a Arc<Self>,
        lease: &'a pb::Lease,
        tasks: &'a [(Self::Task, u32)],
    ) -> impl Future<Output = Result<Arc<Self::Later>>> + Send + 'a;
}

/// Cell tasks read `Q_{k+1..K-1}`.
impl LeaseKind for TrainingContext {
    fn later<'a>(
        w: &'a mut Worker,
        store: &'a PolicyStore,
        ctx: &'a Arc<Self>,
        lease: &'a pb::Lease,
        _: &'a [(TaskKey, u32)],
    ) -> impl Future<Output = Result<Arc<Vec<StepQ>>>> + Send + 'a {
        w.later(store, ctx, lease)
    }
}

/// Grid chunks read `V_{k+1}` of their altitudes.
impl LeaseKind for UncoordinatedContext {
    fn later<'a>(
        w: &'a mut Worker,
        store: &'a PolicyStore,
        ctx: &'a Arc<Self>,
        lease: &'a pb::Lease,
        tasks: &'a [(UncoordinatedTask, u32)],
    ) -> impl Future<Output = Result<Arc<NextTables>>> + Send + 'a {
        let mut altitudes: Vec<usize> = tasks.iter().map(|(t, _)| t.altitude).collect();
        altitudes.sort_unstable();
        altitudes.dedup();
        async move { Ok(Arc::new(w.tables(store, ctx, lease, &altitudes).await?)) }
    }
}

/// The leases this worker holds, each with the flag its heartbeats set
/// once the coordinator says the lease (or the job) is gone.
type Held = Arc<std::sync::Mutex<HashMap<u64, Arc<AtomicBool>>>>;

fn lock(h: &Held) -> std::sync::MutexGuard<'_, HashMap<u64, Arc<AtomicBool>>> {
    // The map holds flags only: a panic elsewhere cannot leave it torn.
    h.lock().unwrap_or_else(|p| p.into_inner())
}

/// Aborts a background task when the session that owns it ends.
struct AbortOnDrop(tokio::task::JoinHandle<()>);

impl Drop for AbortOnDrop {
    fn drop(&mut self) {
        self.0.abort();
    }
}

/// Heartbeats for the whole session, naming every lease held, so a long
/// lease (and the fetch of what it needs) stays alive and the worker stays
/// live between leases.
fn spawn_heartbeats(
    mut c: Client,
    worker_id: u64,
    every: Duration,
    held: Held,
) -> tokio::task::JoinHandle<()> {
    tokio::spawn(async move {
        let mut tick = tokio::time::interval(every);
        tick.tick().await;
        loop {
            tick.tick().await;
            let lease_ids: Vec<u64> = lock(&held).keys().copied().collect();
            match c.heartbeat(pb::HeartbeatRequest { worker_id, lease_ids }).await {
                Ok(r) => {
                    let r = r.into_inner();
                    let held = lock(&held);
                    for (id, flag) in held.iter() {
                        if r.job_over || r.lost_lease_ids.contains(id) {
                            flag.store(true, Ordering::Relaxed);
                        }
                    }
                }
                Err(e) => tracing::debug!(error = e.message(), "heartbeat failed"),
            }
        }
    })
}

/// How many tasks to ask for: enough for about [`LeaseSizer::TARGET`] of
/// work a lease, so the per-lease cost (two RPCs, a hand-off to the pool,
/// validation) stays around 1% however long a task is, while a step's last
/// lease still ends soon after the others. `--max-tasks` fixes the size.
struct LeaseSizer {
    fixed: Option<u32>,
    threads: u32,
    /// Smoothed seconds of wall time per task on this worker.
    per_task: Option<f64>,
}

impl LeaseSizer {
    const TARGET: Duration = Duration::from_millis(150);

    fn new(fixed: Option<u32>, threads: usize) -> Self {
        LeaseSizer {
            fixed,
            threads: threads.max(1) as u32,
            per_task: None,
        }
    }

    fn observe(&mut self, tasks: usize, wall: Duration) {
        if tasks == 0 {
            return;
        }
        let x = wall.as_secs_f64() / tasks as f64;
        self.per_task = Some(self.per_task.map_or(x, |p| 0.7 * p + 0.3 * x));
    }

    fn tasks(&self) -> u32 {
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

/// What a lease request came back with.
enum Reply {
    Lease(pb::Lease),
    Wait(Duration),
    Done(Exit),
    /// The coordinator restarted or is gone (register again).
    Lost(String),
}

/// Everything a lease request needs, cheap to clone into a future.
struct LeaseAsk {
    client: Client,
    worker_id: u64,
    max_tasks: u32,
}

impl LeaseAsk {
    async fn lease(&self) -> Result<Reply> {
        let t0 = Instant::now();
        let reply = self
            .client
            .clone()
            .lease(pb::LeaseRequest {
                worker_id: self.worker_id,
                max_tasks: self.max_tasks,
            })
            .await;
        tracing::debug!(ms = t0.elapsed().as_secs_f64() * 1e3, "lease request");
        let reply = match reply {
            Ok(r) => r.into_inner(),
            Err(s) if coordinator_lost(&s) => return Ok(Reply::Lost(s.message().to_string())),
            Err(s) => bail!("lease: {}", s.message()),
        };
        Ok(match reply.outcome {
            Some(pb::lease_reply::Outcome::Done(d)) => Reply::Done(if d.error.is_empty() {
                Exit::Complete(d.policy_digest)
            } else {
                Exit::JobFailed(d.error)
            }),
            Some(pb::lease_reply::Outcome::Wait(w)) => {
                Reply::Wait(Duration::from_millis(w.retry_after_ms.clamp(10, 5000) as u64))
            }
            Some(pb::lease_reply::Outcome::Lease(l)) => Reply::Lease(l),
            None => bail!("coordinator sent an empty lease reply"),
        })
    }
}

/// Submits one lease's results, unless the lease was lost meanwhile, and
/// stops heartbeating it.
async fn submit(
    mut client: Client,
    worker_id: u64,
    (lease_id, k): (u64, u32),
    requests: Vec<pb::SubmitRequest>,
    lost: Arc<AtomicBool>,
    held: Held,
) -> Result<()> {
    let t0 = Instant::now();
    let r = async {
        if lost.load(Ordering::Relaxed) {
            tracing::warn!(lease = lease_id, "lease lost while working; results dropped");
            return Ok(());
        }
        for mut req in requests {
            req.worker_id = worker_id;
            req.lease_id = lease_id;
            match client.submit(req).await {
                Ok(r) => {
                    let r = r.into_inner();
                    tracing::debug!(
                        k,
                        lease = lease_id,
                        accepted = r.accepted,
                        ignored = r.ignored,
                        "submitted"
                    );
                }
                Err(s) if s.code() == Code::InvalidArgument => {
                    // Our own result was refused; the lease is void and the
                    // coordinator leases the tasks again.
                    tracing::error!(error = s.message(), "coordinator rejected a result");
                    return Ok(());
                }
                Err(s) => return Err(anyhow::Error::from(s)),
            }
        }
        Ok(())
    }
    .await;
    lock(&held).remove(&lease_id);
    tracing::debug!(lease = lease_id, ms = t0.elapsed().as_secs_f64() * 1e3, "submit");
    r
}

/// Waits for a submission: `Ok(Some(why))` when the coordinator was lost
/// on the way (register again), an error for anything else.
async fn settle(h: tokio::task::JoinHandle<Result<()>>) -> Result<Option<String>> {
    match h.await.context("submission task")? {
        Ok(()) => Ok(None),
        Err(e) => match e.downcast_ref::<tonic::Status>() {
            Some(s) if coordinator_lost(s) => Ok(Some(s.message().to_string())),
            _ => Err(e),
        },
    }
}

/// The test-only pause of [`WorkerOptions::task_delay`].
fn pace(delay: Duration) {
    if !delay.is_zero() {
        std::thread::sleep(delay);
    }
}

/// Runs `f` on the worker's rayon pool and awaits it without blocking the
/// runtime: one hand-off to the pool (`spawn_blocking` + `install` took
/// two, 0.2 ms a lease). A panic comes back as its message.
async fn on_pool<T: Send + 'static>(
    pool: &rayon::ThreadPool,
    f: impl FnOnce() -> T + Send + 'static,
) -> Result<T, String> {
    let (tx, rx) = tokio::sync::oneshot::channel();
    pool.spawn(move || {
        let r = std::panic::catch_unwind(std::panic::AssertUnwindSafe(f)).map_err(|p| {
            p.downcast_ref::<&str>()
                .map(|s| s.to_string())
                .or_else(|| p.downcast_ref::<String>().cloned())
                .unwrap_or_else(|| "unknown panic".into())
        });
        let _ = tx.send(r);
    });
    rx.await
        .map_err(|_| "the worker pool dropped the task".to_string())?
}

/// Every task of a lease failed retryably with `msg`.
fn retryable<K: Copy, R>(tasks: &[(K, u32)], msg: &str) -> Vec<Outcome<K, R>> {
    tasks
        .iter()
        .map(|&(t, a)| (t, a, Err((pb::FailureKind::Retryable, msg.to_string()))))
        .collect()
}

/// A panic in a task is a bug in that task's inputs or code:
/// deterministic, bounded by the coordinator.
fn panicked<K: Copy, R>(tasks: &[(K, u32)], e: &str) -> Vec<Outcome<K, R>> {
    tasks
        .iter()
        .map(|&(t, a)| {
            (
                t,
                a,
                Err((pb::FailureKind::Deterministic, format!("task panicked: {e}"))),
            )
        })
        .collect()
}

fn chaos_failure(id: TaskId, attempt: u32) -> pb::TaskFailure {
    tracing::warn!("chaos: reporting a retryable failure");
    pb::TaskFailure::new(
        id,
        attempt,
        pb::FailureKind::Retryable,
        "chaos: injected retryable failure".into(),
    )
}

/// The coordinator restarted or is gone: register again (a resumed
/// coordinator does not know this worker's id).
fn coordinator_lost(s: &tonic::Status) -> bool {
    matches!(
        s.code(),
        Code::NotFound | Code::Unavailable | Code::Unknown | Code::Cancelled
    )
}

/// Sets up tracing for a binary (plain or JSON lines, filter from RUST_LOG).
/// Resolves on SIGINT or SIGTERM (orchestrators such as Kubernetes stop a
/// pod with SIGTERM; without this the process dies with 143 and no clean
/// shutdown).
pub async fn shutdown_signal() {
    #[cfg(unix)]
    {
        use tokio::signal::unix::{signal, SignalKind};
        match signal(SignalKind::terminate()) {
            Ok(mut term) => {
                tokio::select! {
                    _ = term.recv() => {}
                    _ = tokio::signal::ctrl_c() => {}
                }
            }
            Err(_) => {
                let _ = tokio::signal::ctrl_c().await;
            }
        }
    }
    #[cfg(not(unix))]
    {
        let _ = tokio::signal::ctrl_c().await;
    }
}

pub fn init_tracing(json: bool, default: &str) {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new(default));
    // Colour only on a terminal: escape codes in a log file or a pod's log
    // are noise (NO_COLOR is honoured too).
    use std::io::IsTerminal;
    let ansi = std::io::stderr().is_terminal() && std::env::var_os("NO_COLOR").is_none();
    let b = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_ansi(ansi)
        .with_writer(std::io::stderr);
    // A second init (tests, local mode) keeps the first subscriber.
    let _ = if json { b.json().try_init() } else { b.try_init() };
}
