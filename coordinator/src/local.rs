//! Running a job: the gRPC server on a bound address and, in local mode,
//! workers inside this process that connect to it over loopback gRPC (the
//! same protocol and code path as remote workers).

use crate::job::Job;
use crate::service::{bind, serve, TlsFiles};
use anyhow::{anyhow, Result};
use std::sync::Arc;
use std::time::Duration;
use tandem::store::Manifest;
use tandem_worker::{Chaos, Exit, StoreChoice, Worker, WorkerOptions};

pub struct ServeOptions {
    /// `host:port`; port 0 picks a free one.
    pub listen: String,
    pub token: String,
    pub tls: Option<TlsFiles>,
    /// Workers started in this process (0: remote workers only).
    pub local_workers: u32,
    /// Threads per local worker.
    pub threads: usize,
}

/// Serves `job` until it ends and returns the policy digest. `on_listen`
/// sees the bound URL (port-0 servers are announced this way).
pub async fn run(
    job: Arc<Job>,
    manifest: Manifest,
    opts: ServeOptions,
    on_listen: impl FnOnce(&str),
) -> Result<String> {
    let (listener, addr) = bind(&opts.listen).await?;
    let scheme = if opts.tls.is_some() { "https" } else { "http" };
    on_listen(&format!("{scheme}://{addr}"));
    let (stop_tx, stop_rx) = tokio::sync::watch::channel(false);
    let server = {
        let job = Arc::clone(&job);
        let mut rx = stop_rx.clone();
        let token = opts.token.clone();
        let tls = opts.tls;
        tokio::spawn(async move {
            serve(job, listener, &token, tls, async move {
                let _ = rx.wait_for(|s| *s).await;
            })
            .await
        })
    };
    let host = if addr.ip().is_unspecified() {
        format!("127.0.0.1:{}", addr.port())
    } else {
        addr.to_string()
    };
    let mut workers = Vec::new();
    for i in 0..opts.local_workers {
        let w = WorkerOptions {
            coordinator: format!("http://{host}"),
            token: opts.token.clone(),
            threads: opts.threads,
            name: format!("local-{i}"),
            store: StoreChoice::Handle(job.store.clone()),
            ca_cert: None,
            max_tasks: None,
            give_up_after: Duration::from_secs(30),
            chaos: Chaos::None,
            task_delay: Duration::ZERO,
        };
        let rx = stop_rx.clone();
        workers.push(tokio::spawn(async move { Worker::new(w)?.run(rx).await }));
    }
    let result = tokio::select! {
        r = job.drive(manifest) => r,
        _ = tandem_worker::shutdown_signal() => Err(anyhow!("interrupted (SIGINT or SIGTERM); progress is checkpointed, continue with --resume")),
    };
    if result.is_ok() {
        job.linger(Duration::from_secs(5)).await;
    }
    let _ = stop_tx.send(true);
    for w in workers {
        match w.await {
            Ok(Ok(Exit::Complete(_) | Exit::Shutdown | Exit::JobFailed(_))) => {}
            Ok(Err(e)) => tracing::warn!(error = %format!("{e:#}"), "local worker ended with an error"),
            Err(e) => tracing::warn!(error = %e, "local worker panicked"),
        }
    }
    if let Ok(Err(e)) = server.await {
        tracing::warn!(error = %format!("{e:#}"), "server ended with an error");
    }
    result
}
