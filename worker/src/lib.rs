//! The Tandem worker: registers with a coordinator, leases batches of
//! tasks, runs them on its own rayon pool, heartbeats while it works and
//! submits one result (or classified failure) per task.
//!
//! Everything a task needs comes from the policy store by content hash
//! (job inputs, later policy steps) and is cached, so a worker holds no
//! state the coordinator depends on: killing one at any moment loses at
//! most its current leases, which the coordinator leases again.
//!
//! The tokio runtime only talks (RPCs, heartbeats, store reads); the CPU
//! work runs on rayon through `spawn_blocking`.

use anyhow::{anyhow, bail, Context, Result};
use rayon::prelude::*;
use std::collections::HashMap;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};
use tandem::lasso::LassoWorkspace;
use tandem::policy::{StepBlob, StepQ};
use tandem::store::PolicyStore;
use tandem::training::{FitRecord, TaskKey, TrainingContext, TrainingError};
use tandem::{Config, RollLibrary};
use tandem_proto::pb::coordinator_client::CoordinatorClient;
use tandem_proto::{pb, AddToken, MAX_MESSAGE_BYTES, PROTOCOL_VERSION};
use tokio::sync::watch;
use tonic::codegen::InterceptedService;
use tonic::transport::{Certificate, Channel, ClientTlsConfig, Endpoint};
use tonic::Code;

type Client = CoordinatorClient<InterceptedService<Channel, AddToken>>;

/// One task's result or classified failure, with its attempt.
type TaskOutcome = (TaskKey, u32, Result<FitRecord, (pb::FailureKind, String)>);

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
    /// Submit a result with a wrong number of coefficients once.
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
    /// Tasks asked for per lease [default: 4 per thread].
    pub max_tasks: Option<u32>,
    /// Give up when the coordinator is unreachable this long.
    pub give_up_after: Duration,
    pub chaos: Chaos,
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

/// A job's context, built once per (config, roll library) and reused.
struct JobCache {
    key: (String, String),
    ctx: Arc<TrainingContext>,
    /// Decoded later steps by blob hash.
    steps: HashMap<String, Arc<StepQ>>,
    /// The `Q_{k+1..}` slice of the step being worked on.
    later: Option<(usize, Vec<String>, Arc<Vec<StepQ>>)>,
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
        let url = self.opts.coordinator.clone();
        let mut ep = Endpoint::from_shared(url.clone())
            .map_err(|e| anyhow!("--coordinator {url}: not a valid URL: {e}"))?
            .connect_timeout(Duration::from_secs(5))
            .tcp_nodelay(true);
        if url.starts_with("https://") {
            let mut tls = ClientTlsConfig::new();
            if let Some(ca) = &self.opts.ca_cert {
                tls = tls.ca_certificate(Certificate::from_pem(ca));
            }
            ep = ep
                .tls_config(tls)
                .map_err(|e| anyhow!("TLS configuration: {e}"))?;
        }
        let channel = ep.connect().await?;
        let add = AddToken::new(&self.opts.token)?;
        Ok(CoordinatorClient::with_interceptor(channel, add)
            .max_decoding_message_size(MAX_MESSAGE_BYTES)
            .max_encoding_message_size(MAX_MESSAGE_BYTES))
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
                Ok(PolicyStore::open(&url)?)
            }
        }
    }

    /// The job context for these inputs, built once.
    async fn context(&mut self, store: &PolicyStore, inputs: &pb::JobInputs) -> Result<Arc<TrainingContext>> {
        let key = (inputs.config_blob.clone(), inputs.roll_library_blob.clone());
        if let Some(c) = &self.cache {
            if c.key == key {
                return Ok(Arc::clone(&c.ctx));
            }
        }
        let cfg_bytes = store.get_blob(&inputs.config_blob).await?;
        let lib_bytes = store.get_blob(&inputs.roll_library_blob).await?;
        let cfg = Config::from_toml_str(
            &String::from_utf8(cfg_bytes).context("job config blob is not UTF-8")?,
            &format!("config blob {}", inputs.config_blob),
        )?;
        let lib = RollLibrary::from_csv(
            &String::from_utf8(lib_bytes).context("roll library blob is not UTF-8")?,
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
        let pool = Arc::clone(&self.pool);
        let t0 = Instant::now();
        let ctx = tokio::task::spawn_blocking(move || pool.install(|| TrainingContext::new(&cfg, &lib)))
            .await
            .context("building the job context")??;
        tracing::info!(
            secs = t0.elapsed().as_secs_f64(),
            job = inputs.job,
            "job context built"
        );
        let ctx = Arc::new(ctx);
        self.cache = Some(JobCache {
            key,
            ctx: Arc::clone(&ctx),
            steps: HashMap::new(),
            later: None,
        });
        Ok(ctx)
    }

    /// `Q_{k+1..K-1}` for a lease, from cache or store.
    async fn later(&mut self, store: &PolicyStore, lease: &pb::Lease) -> Result<Arc<Vec<StepQ>>> {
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
        let (n_rp, n_cells) = (cache.ctx.roll_pairs().len(), cache.ctx.n_cells());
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

    /// Runs until the job ends or `stop` turns true.
    pub async fn run(&mut self, mut stop: watch::Receiver<bool>) -> Result<Exit> {
        'session: loop {
            let Some((mut client, reg)) = self.register(&mut stop).await? else {
                return Ok(Exit::Shutdown);
            };
            let inputs = reg
                .inputs
                .ok_or_else(|| anyhow!("coordinator sent no job inputs"))?;
            let worker_id = reg.worker_id;
            let hb = Duration::from_millis(reg.heartbeat_interval_ms.clamp(50, 60_000) as u64);
            tracing::info!(worker_id, job = inputs.job, "registered");
            let store = self.store(&inputs).await?;
            let ctx = self.context(&store, &inputs).await?;
            let max_tasks = self.opts.max_tasks.unwrap_or(4 * self.opts.threads.max(1) as u32);
            loop {
                if *stop.borrow() {
                    return Ok(Exit::Shutdown);
                }
                let reply = client.lease(pb::LeaseRequest { worker_id, max_tasks }).await;
                let reply = match reply {
                    Ok(r) => r.into_inner(),
                    Err(s) if coordinator_lost(&s) => {
                        tracing::warn!(error = s.message(), "lost the coordinator; registering again");
                        continue 'session;
                    }
                    Err(s) => bail!("lease: {}", s.message()),
                };
                match reply.outcome {
                    Some(pb::lease_reply::Outcome::Done(d)) => {
                        return Ok(if d.error.is_empty() {
                            Exit::Complete(d.policy_digest)
                        } else {
                            Exit::JobFailed(d.error)
                        });
                    }
                    Some(pb::lease_reply::Outcome::Wait(w)) => {
                        let d = Duration::from_millis(w.retry_after_ms.clamp(10, 5000) as u64);
                        tokio::select! {
                            _ = tokio::time::sleep(d) => {}
                            _ = stop.changed() => {}
                        }
                    }
                    Some(pb::lease_reply::Outcome::Lease(lease)) => {
                        if self.opts.chaos == Chaos::Hang {
                            tracing::warn!("chaos: hanging with a lease");
                            self.hung = true;
                            std::future::pending::<()>().await;
                        }
                        match self.work(&mut client, worker_id, &store, &ctx, lease, hb).await {
                            Ok(()) => {}
                            Err(e) => {
                                if let Some(s) = e.downcast_ref::<tonic::Status>() {
                                    if coordinator_lost(s) {
                                        tracing::warn!(
                                            error = s.message(),
                                            "lost the coordinator; registering again"
                                        );
                                        continue 'session;
                                    }
                                }
                                return Err(e);
                            }
                        }
                    }
                    None => bail!("coordinator sent an empty lease reply"),
                }
            }
        }
    }

    /// One lease: compute its tasks while heartbeating, then submit.
    async fn work(
        &mut self,
        client: &mut Client,
        worker_id: u64,
        store: &PolicyStore,
        ctx: &Arc<TrainingContext>,
        lease: pb::Lease,
        hb: Duration,
    ) -> Result<()> {
        let k = lease.k as usize;
        let tasks: Vec<(TaskKey, u32)> = lease
            .tasks
            .iter()
            .map(|t| Ok((tandem_proto::required_key(t.key, "tasks.key")?, t.attempt)))
            .collect::<Result<_, tandem_proto::ConvertError>>()?;
        let later = match self.later(store, &lease).await {
            Ok(l) => Ok(l),
            // The store being unreachable is transient: hand the tasks back.
            Err(e) => Err(format!("{e:#}")),
        };
        let lost = Arc::new(AtomicBool::new(false));
        // Heartbeats on their own task, so a long lease stays alive.
        let hb_task = {
            let mut c = client.clone();
            let lost = Arc::clone(&lost);
            let id = lease.lease_id;
            tokio::spawn(async move {
                let mut tick = tokio::time::interval(hb);
                tick.tick().await;
                loop {
                    tick.tick().await;
                    match c
                        .heartbeat(pb::HeartbeatRequest {
                            worker_id,
                            lease_ids: vec![id],
                        })
                        .await
                    {
                        Ok(r) => {
                            let r = r.into_inner();
                            if r.job_over || r.lost_lease_ids.contains(&id) {
                                lost.store(true, Ordering::Relaxed);
                            }
                        }
                        Err(e) => tracing::debug!(error = e.message(), "heartbeat failed"),
                    }
                }
            })
        };
        let results: Vec<TaskOutcome> = match later {
            Err(msg) => tasks
                .iter()
                .map(|&(t, a)| (t, a, Err((pb::FailureKind::Retryable, msg.clone()))))
                .collect(),
            Ok(later) => {
                let pool = Arc::clone(&self.pool);
                let ctx = Arc::clone(ctx);
                let lost2 = Arc::clone(&lost);
                let tasks2 = tasks.clone();
                let computed = tokio::task::spawn_blocking(move || {
                    pool.install(|| {
                        tasks2
                            .par_iter()
                            .map_init(LassoWorkspace::default, |ws, &(t, a)| {
                                if lost2.load(Ordering::Relaxed) {
                                    return (t, a, None);
                                }
                                let r = ctx.run_task_with(ws, t, &later);
                                (t, a, Some(r))
                            })
                            .collect::<Vec<_>>()
                    })
                })
                .await;
                match computed {
                    Ok(v) => v
                        .into_iter()
                        .filter_map(|(t, a, r)| {
                            let r = r?;
                            Some((t, a, r.map(|f| FitRecord::new(t, &f)).map_err(classify)))
                        })
                        .collect(),
                    // A panic in a task is a bug in that task's inputs or
                    // code: deterministic, bounded by the coordinator.
                    Err(e) => tasks
                        .iter()
                        .map(|&(t, a)| {
                            (
                                t,
                                a,
                                Err((pb::FailureKind::Deterministic, format!("task panicked: {e}"))),
                            )
                        })
                        .collect(),
                }
            }
        };
        hb_task.abort();
        if lost.load(Ordering::Relaxed) {
            tracing::warn!(
                lease = lease.lease_id,
                "lease lost while working; results dropped"
            );
            return Ok(());
        }
        let mut req = pb::SubmitRequest {
            worker_id,
            lease_id: lease.lease_id,
            fits: Vec::new(),
            failures: Vec::new(),
            release: false,
        };
        for (i, (t, a, r)) in results.into_iter().enumerate() {
            match r {
                Ok(mut rec) => {
                    if !self.chaos_used && i == 0 {
                        match self.opts.chaos {
                            Chaos::FailOnce => {
                                self.chaos_used = true;
                                tracing::warn!("chaos: reporting a retryable failure");
                                req.failures.push(pb::TaskFailure {
                                    key: Some(t.into()),
                                    attempt: a,
                                    kind: pb::FailureKind::Retryable as i32,
                                    message: "chaos: injected retryable failure".into(),
                                });
                                continue;
                            }
                            Chaos::Malformed => {
                                self.chaos_used = true;
                                tracing::warn!("chaos: sending a malformed result");
                                rec.coef.pop();
                            }
                            Chaos::None | Chaos::Hang => {}
                        }
                    }
                    req.fits.push(pb::CellFit::from_record(&rec, a));
                }
                Err((kind, message)) => req.failures.push(pb::TaskFailure {
                    key: Some(t.into()),
                    attempt: a,
                    kind: kind as i32,
                    message,
                }),
            }
        }
        match client.submit(req).await {
            Ok(r) => {
                let r = r.into_inner();
                tracing::debug!(
                    k,
                    lease = lease.lease_id,
                    accepted = r.accepted,
                    ignored = r.ignored,
                    "submitted"
                );
                Ok(())
            }
            Err(s) if s.code() == Code::InvalidArgument => {
                // Our own result was refused; the lease is void and the
                // coordinator leases the tasks again.
                tracing::error!(error = s.message(), "coordinator rejected a result");
                Ok(())
            }
            Err(s) => Err(s.into()),
        }
    }
}

/// The coordinator restarted or is gone: register again (a resumed
/// coordinator does not know this worker's id).
fn coordinator_lost(s: &tonic::Status) -> bool {
    matches!(
        s.code(),
        Code::NotFound | Code::Unavailable | Code::Unknown | Code::Cancelled
    )
}

/// Every training error is a property of the task's inputs (a fit that
/// does not converge, a task outside the job): retrying the same pure
/// function gives the same error, so the coordinator bounds these.
/// Transient trouble (store reads) is classified retryable where it occurs.
fn classify(e: TrainingError) -> (pb::FailureKind, String) {
    (pb::FailureKind::Deterministic, e.to_string())
}

/// Sets up tracing for a binary (plain or JSON lines, filter from RUST_LOG).
pub fn init_tracing(json: bool, default: &str) {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new(default));
    let b = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr);
    // A second init (tests, local mode) keeps the first subscriber.
    let _ = if json { b.json().try_init() } else { b.try_init() };
}
