//! `tandem-worker`: leases tasks from a coordinator and runs them.

#![cfg_attr(not(test), deny(clippy::unwrap_used, clippy::expect_used))]

use anyhow::{Context, Result};
use clap::Parser;
use std::process::ExitCode;
use std::time::Duration;
#[cfg(feature = "test-hooks")]
use tandem_worker::Chaos;
use tandem_worker::{init_tracing, Exit, StoreChoice, TestHooks, Worker, WorkerOptions};

/// Leases training tasks from a Tandem coordinator, simulates and fits
/// them. The job token comes from TANDEM_TOKEN.
#[derive(Debug, Parser)]
#[command(name = "tandem-worker", version)]
struct Args {
    /// Coordinator URL, e.g. http://coordinator:7070 (https:// for TLS).
    #[arg(long, value_name = "URL")]
    coordinator: String,
    /// Compute threads [default: all cores].
    #[arg(long, value_name = "N", value_parser = clap::value_parser!(u32).range(1..=4096))]
    threads: Option<u32>,
    /// Open this store URL instead of the one the coordinator names (same
    /// store, other path or endpoint).
    #[arg(long, value_name = "URL")]
    store: Option<String>,
    /// Name shown in `tandem status` [default: host name and process id].
    #[arg(long)]
    name: Option<String>,
    /// PEM CA certificate that signed the coordinator's TLS certificate.
    #[arg(long, value_name = "FILE")]
    ca_cert: Option<std::path::PathBuf>,
    /// Tasks asked for per lease [default: sized for about 150 ms of work,
    /// from the measured time per task; 4 per thread at first].
    #[arg(long, value_name = "N", value_parser = clap::value_parser!(u32).range(1..=100_000))]
    max_tasks: Option<u32>,
    /// Give up when the coordinator has been unreachable this long.
    #[arg(long, value_name = "SECONDS", default_value_t = 600)]
    give_up_after: u64,
    /// JSON log lines (for clusters).
    #[arg(long)]
    log_json: bool,
    /// Fault injection for the end-to-end tests (the `test-hooks` feature
    /// only: a release build has no such flag and reads no such variable).
    #[cfg(feature = "test-hooks")]
    #[arg(long, hide = true, env = "TANDEM_CHAOS", default_value = "none")]
    chaos: Chaos,
    /// Test-only pacing: every task also sleeps this many milliseconds
    /// (the `test-hooks` feature only).
    #[cfg(feature = "test-hooks")]
    #[arg(long, hide = true, env = "TANDEM_TEST_TASK_DELAY_MS", default_value_t = 0)]
    task_delay_ms: u64,
}

fn main() -> ExitCode {
    let args = Args::parse();
    init_tracing(args.log_json, "info");
    match run(args) {
        Ok(Exit::Complete(d)) => {
            tracing::info!(digest = d, "job complete");
            ExitCode::SUCCESS
        }
        Ok(Exit::Shutdown) => ExitCode::SUCCESS,
        Ok(Exit::JobFailed(e)) => {
            eprintln!("error: the job failed on the coordinator: {e}");
            ExitCode::from(3)
        }
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}

#[cfg(feature = "test-hooks")]
fn test_hooks(args: &Args) -> TestHooks {
    TestHooks::new(args.chaos, Duration::from_millis(args.task_delay_ms))
}

#[cfg(not(feature = "test-hooks"))]
fn test_hooks(_: &Args) -> TestHooks {
    TestHooks::default()
}

fn run(args: Args) -> Result<Exit> {
    let hooks = test_hooks(&args);
    let token = std::env::var(tandem_proto::TOKEN_ENV)
        .context("TANDEM_TOKEN is not set: workers must present the job's token")?;
    let ca_cert = match &args.ca_cert {
        Some(p) => Some(
            tandem::num::bounded::read(p, tandem_proto::MAX_PEM_BYTES)
                .with_context(|| format!("--ca-cert {}", p.display()))?,
        ),
        None => None,
    };
    let threads = args
        .threads
        .map(|n| n as usize)
        .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()));
    let name = args.name.unwrap_or_else(|| {
        let host = std::fs::read_to_string("/etc/hostname").unwrap_or_default();
        format!("{}-{}", host.trim(), std::process::id())
    });
    let opts = WorkerOptions {
        coordinator: args.coordinator,
        token,
        threads,
        name,
        store: StoreChoice::Url(args.store),
        ca_cert,
        max_tasks: args.max_tasks,
        give_up_after: Duration::from_secs(args.give_up_after),
        hooks,
    };
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()?;
    rt.block_on(async move {
        let (tx, rx) = tokio::sync::watch::channel(false);
        tokio::spawn(async move {
            tandem_worker::shutdown_signal().await;
            tracing::info!("shutdown requested: finishing the current lease");
            let _ = tx.send(true);
        });
        Worker::new(opts)?.run(rx).await
    })
}
