//! Running a job: the gRPC server on a bound address and, in local mode,
//! workers inside this process that connect to it over loopback gRPC (the
//! same protocol and code path as remote workers).

use anyhow::{anyhow, Result};
use std::sync::Arc;
use std::time::Duration;
use tandem::store::Manifest;
use tandem_coordinator::job::Job;
use tandem_coordinator::service::{bind, serve, server, TlsFiles};
use tandem_worker::{Exit, StoreChoice, TestHooks, Worker, WorkerOptions};
use tokio::task::JoinSet;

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

/// The job's listener, bound, and its server with the TLS material
/// checked: what can refuse a start, done before the job is opened, so a
/// refused start writes nothing to the store.
pub struct Listening {
    listener: tokio::net::TcpListener,
    addr: std::net::SocketAddr,
    server: tonic::transport::Server,
}

/// Checks the TLS material and binds `opts.listen`.
pub async fn listen(opts: &ServeOptions) -> Result<Listening> {
    // TLS material is checked before anything is announced.
    let server = server(opts.tls.as_ref())?;
    let (listener, addr) = bind(&opts.listen).await?;
    Ok(Listening {
        listener,
        addr,
        server,
    })
}

/// Serves `job` on `listening` (from [`listen`]) until it ends and returns
/// the policy digest. `on_listen` sees the bound URL (port-0 servers are
/// announced this way).
///
/// A local worker or server task that dies fails the job with its error
/// (a job nobody can finish must not wait forever); progress stays
/// checkpointed for `--resume`.
pub async fn run(
    job: Arc<Job>,
    manifest: Manifest,
    opts: ServeOptions,
    listening: Listening,
    on_listen: impl FnOnce(&str),
) -> Result<String> {
    let Listening {
        listener,
        addr,
        server: server_cfg,
    } = listening;
    let scheme = if opts.tls.is_some() { "https" } else { "http" };
    let (stop_tx, stop_rx) = tokio::sync::watch::channel(false);
    let mut servers = JoinSet::new();
    let spawn_server = |servers: &mut JoinSet<Result<()>>, listener, cfg| {
        let (job, token, mut rx) = (Arc::clone(&job), opts.token.clone(), stop_rx.clone());
        servers.spawn(async move {
            serve(job, listener, &token, cfg, async move {
                let _ = rx.wait_for(|s| *s).await;
            })
            .await
        });
    };
    spawn_server(&mut servers, listener, server_cfg);
    // Local workers dial loopback. Behind TLS they get a plaintext listener
    // of their own on 127.0.0.1 (same service, same token): the served
    // certificate is for the cluster's name and CA, which a loopback dial
    // cannot verify, and in-process traffic gains nothing from TLS.
    let local_host = if opts.local_workers == 0 {
        String::new()
    } else if opts.tls.is_some() {
        let (l, a) = bind("127.0.0.1:0").await?;
        spawn_server(&mut servers, l, server(None)?);
        a.to_string()
    } else if addr.ip().is_unspecified() {
        format!("127.0.0.1:{}", addr.port())
    } else {
        addr.to_string()
    };
    on_listen(&format!("{scheme}://{addr}"));
    let mut workers = JoinSet::new();
    for i in 0..opts.local_workers {
        let name = format!("local-{i}");
        let w = WorkerOptions {
            coordinator: format!("http://{local_host}"),
            token: opts.token.clone(),
            threads: opts.threads,
            name: name.clone(),
            store: StoreChoice::Handle(job.store.clone()),
            ca_cert: None,
            max_tasks: None,
            give_up_after: Duration::from_secs(30),
            hooks: TestHooks::default(),
        };
        let rx = stop_rx.clone();
        workers.spawn(async move { (name, async move { Worker::new(w)?.run(rx).await }.await) });
    }
    let drive = job.drive(manifest);
    tokio::pin!(drive);
    let signal = tandem_worker::shutdown_signal();
    tokio::pin!(signal);
    let period = job.lease_period().await.unwrap_or(Duration::from_secs(3600));
    let mut renew = tokio::time::interval_at(tokio::time::Instant::now() + period, period);
    let result = loop {
        tokio::select! {
            _ = renew.tick() => if let Err(e) = job.renew_lease().await {
                break Err(e);
            },
            r = &mut drive => break r,
            _ = &mut signal => break Err(anyhow!("interrupted (SIGINT or SIGTERM); progress is checkpointed, continue with --resume")),
            Some(r) = servers.join_next() => {
                let why = match r {
                    Ok(Ok(())) => "stopped".to_string(),
                    Ok(Err(e)) => format!("failed: {e:#}"),
                    Err(e) => format!("panicked: {e}"),
                };
                break Err(anyhow!("the coordinator's gRPC server {why}; progress is checkpointed, continue with --resume"));
            }
            Some(r) = workers.join_next(), if !workers.is_empty() => if let Some(why) = worker_failure(r) {
                break Err(anyhow!("{why}; progress is checkpointed, fix the cause and --resume"));
            },
        }
    };
    match &result {
        Ok(_) => job.linger(Duration::from_secs(5)).await,
        // The driver may still be mid-step: mark the job over so remote
        // workers are told, not left leasing from a job that will not end.
        Err(e) => job.abort(&format!("{e:#}")),
    }
    let _ = stop_tx.send(true);
    while let Some(w) = workers.join_next().await {
        if let Some(why) = worker_failure(w) {
            tracing::warn!(error = why, "local worker ended with an error");
        }
    }
    while let Some(r) = servers.join_next().await {
        if let Ok(Err(e)) = r {
            tracing::warn!(error = %format!("{e:#}"), "server ended with an error");
        }
    }
    job.release_lease().await;
    result
}

/// What a local worker's end says about the job: `None` when it ended
/// because the job did (the driver reports that), else why it stopped.
fn worker_failure(r: Result<(String, Result<Exit>), tokio::task::JoinError>) -> Option<String> {
    match r {
        Ok((_, Ok(Exit::Complete(_) | Exit::Shutdown | Exit::JobFailed(_)))) => None,
        Ok((name, Err(e))) => Some(format!("local worker {name} stopped: {e:#}")),
        Err(e) => Some(format!("a local worker panicked: {e}")),
    }
}

#[cfg(test)]
mod tests {
    //! A local worker that dies fails the job with the worker's error
    //! instead of leaving the coordinator waiting forever (issue 11).

    use super::*;
    use tandem::rmc::training::TrainingContext;
    use tandem::store::PolicyStore;
    use tandem::RollLibrary;
    use tandem_coordinator::job::{open_job, JobContext, JobOptions, StartMode};

    /// Runs `opened` with one local worker of one thread over loopback:
    /// the job, and its end (`Err` if it has not ended within 120 s).
    fn run_one_worker(
        rt: &tokio::runtime::Runtime,
        store: &PolicyStore,
        opened: tandem_coordinator::job::OpenedJob,
        cfg: &tandem::Config,
        lib: &RollLibrary,
    ) -> (Arc<Job>, Result<Result<String>, tokio::time::error::Elapsed>) {
        let ctx = TrainingContext::new(cfg, lib).unwrap();
        let job = Job::new(
            store.clone(),
            &opened,
            JobContext::Coordinated(Arc::new(ctx)),
            JobOptions::default(),
        );
        let opts = ServeOptions {
            listen: "127.0.0.1:0".into(),
            token: "t".into(),
            tls: None,
            local_workers: 1,
            threads: 1,
        };
        let listening = rt.block_on(listen(&opts)).unwrap();
        let run = run(Arc::clone(&job), opened.manifest, opts, listening, |_| {});
        let end = rt.block_on(async { tokio::time::timeout(Duration::from_secs(120), run).await });
        (job, end)
    }

    #[test]
    fn a_local_worker_that_dies_fails_the_job() {
        let cfg = tandem_e2e::tiny_config(41);
        let lib = RollLibrary::for_config(&cfg).unwrap();
        let rt = tokio::runtime::Runtime::new().unwrap();
        let store = PolicyStore::open("memory://").unwrap();
        let opened = rt
            .block_on(open_job(
                &store,
                "dies",
                &cfg,
                &lib,
                tandem::store::JobKind::Coordinated,
                StartMode::New,
            ))
            .unwrap();
        // Damage the roll library blob after the coordinator opened the job:
        // the worker refuses it (hash mismatch) and stops.
        let hex = opened.manifest.roll_library_blob.clone();
        rt.block_on(store.overwrite_raw(&format!("blobs/sha256/{hex}"), b"trajectory,t\n".to_vec()))
            .unwrap();
        let (job, end) = run_one_worker(&rt, &store, opened, &cfg, &lib);
        let result = end.expect("the job must end when its only worker dies, not wait");
        let e = format!("{:#}", result.unwrap_err());
        assert!(
            e.contains("local worker local-0 stopped") && e.contains("corrupt"),
            "{e}"
        );
        // Remote workers asking now are told the job is over.
        assert!(job.status().state == "failed", "{:?}", job.status());
    }

    /// Issue 29: a damaged checkpoint (verify lists it and advises
    /// `--resume`) failed every resume; its tasks are now computed again,
    /// to the same digest.
    #[test]
    fn a_damaged_checkpoint_is_computed_again_on_resume() {
        let cfg = tandem_e2e::tiny_config(42);
        let lib = RollLibrary::for_config(&cfg).unwrap();
        let reference = tandem_e2e::reference_digest(&cfg);
        let rt = tokio::runtime::Runtime::new().unwrap();
        let store = PolicyStore::open("memory://").unwrap();
        let kind = tandem::store::JobKind::Coordinated;
        // A flipped byte, a cut.
        for (i, bad) in [&b"a checkpoinT"[..], b"a check"].into_iter().enumerate() {
            let job = format!("ckpt{i}");
            // A job interrupted mid-step with one checkpoint, then damaged.
            let first = rt
                .block_on(open_job(&store, &job, &cfg, &lib, kind, StartMode::New))
                .unwrap();
            let mut m = first.manifest.clone();
            let hex = rt.block_on(store.put_blob(b"a checkpoint")).unwrap();
            m.record_size(&hex, 12);
            m.version = 1;
            m.in_progress = Some(tandem::store::StepProgress {
                k: cfg.timing.horizon - 1,
                checkpoints: vec![hex.clone()],
            });
            rt.block_on(store.commit(&m)).unwrap();
            rt.block_on(first.lease.unwrap().release()).unwrap();
            rt.block_on(store.overwrite_raw(&format!("blobs/sha256/{hex}"), bad.to_vec()))
                .unwrap();
            let opened = rt
                .block_on(open_job(&store, &job, &cfg, &lib, kind, StartMode::Resume))
                .unwrap();
            assert_eq!(
                opened.manifest.in_progress.as_ref().unwrap().checkpoints,
                vec![hex.clone()]
            );
            let digest = run_one_worker(&rt, &store, opened, &cfg, &lib)
                .1
                .expect("the resumed job ends")
                .expect("a damaged checkpoint does not fail the resume");
            assert_eq!(digest, reference, "damage {i}");
        }
    }
}
