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
//!
//! One file a concern: `options` (what a worker is started with),
//! `register` (registration with retry, the store, job input blobs),
//! `cache` (the job context and the later-step and value-table caches),
//! `session` (the pipelined lease loop, one lease's computation on the
//! pool), `rpc` (a lease request, a submission), `heartbeat` (the
//! session's heartbeat task), `sizer` (how many tasks to ask for) and,
//! with the `test-hooks` feature only, `chaos` (the end-to-end tests'
//! fault injection and pacing).

mod cache;
#[cfg(feature = "test-hooks")]
mod chaos;
mod heartbeat;
mod options;
mod register;
mod rpc;
mod session;
mod sizer;

#[cfg(feature = "test-hooks")]
pub use chaos::Chaos;
pub use options::{StoreChoice, TestHooks, WorkerOptions};

use anyhow::{anyhow, bail, Context, Result};
use cache::{JobCache, JobModel};
use std::sync::Arc;
use tokio::sync::watch;
use tonic::transport::Endpoint;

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

pub struct Worker {
    opts: WorkerOptions,
    pool: Arc<rayon::ThreadPool>,
    cache: Option<JobCache>,
    /// The once-per-process chaos was applied.
    #[cfg(feature = "test-hooks")]
    chaos_used: bool,
    /// Hanging on purpose ([`Chaos::Hang`]).
    #[cfg(feature = "test-hooks")]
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
            #[cfg(feature = "test-hooks")]
            chaos_used: false,
            #[cfg(feature = "test-hooks")]
            hung: false,
        })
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
}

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

/// Sets up tracing for a binary (plain or JSON lines, filter from RUST_LOG).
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
