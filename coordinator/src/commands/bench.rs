//! `tandem bench workers`: throughput of the distributed job with 1, 2, ...
//! in-process workers (one thread each, real loopback gRPC, memory store)
//! against the single-process backward pass on one thread, on the same
//! config. Reports parallel efficiency and the coordinator's overhead per
//! task, and checks every run gives the single-process digest.

use crate::cli::BenchWorkersArgs;
use anyhow::{bail, Result};
use std::sync::Arc;
use std::time::{Duration, Instant};
use tandem::store::{JobKind, PolicyStore};
use tandem::training::TrainingContext;
use tandem::RollLibrary;
use tandem_coordinator::job::{open_job, Job, JobOptions, Model, StartMode};
use tandem_coordinator::local::{self, ServeOptions};

pub fn workers(args: &BenchWorkersArgs) -> Result<()> {
    if args.workers.is_empty() || args.workers.contains(&0) {
        bail!("--workers: give worker counts of at least 1, e.g. --workers 1,2");
    }
    let mut cfg = super::resolve_config(&args.source)?;
    if let Some(h) = args.horizon {
        cfg.timing.horizon = h as usize;
        cfg.validate()?;
    }
    let lib = RollLibrary::for_config(&cfg)?;
    let ctx = Arc::new(TrainingContext::new(&cfg, &lib)?);
    let horizon = cfg.timing.horizon;
    let tasks: usize = (0..horizon).map(|k| ctx.tasks(k).len()).sum();
    let transitions: u64 = (0..horizon).map(|k| ctx.transitions(k)).sum();
    println!(
        "config: horizon {horizon}, {} cells x {} points, {tasks} tasks, {transitions:.3e} transitions",
        ctx.n_cells(),
        cfg.partition.points_per_cell
    );

    let pool = rayon::ThreadPoolBuilder::new().num_threads(1).build()?;
    let t0 = Instant::now();
    let reference = pool
        .install(|| ctx.backward_pass(&|_| {}, &mut |_, _| {}))?
        .digest();
    let single = t0.elapsed().as_secs_f64();
    println!("mode               wall_s   transitions/s  speedup  efficiency  overhead/task");
    println!(
        "single process x1  {single:<8.2} {:<14.3e} {:<8} {:<11} -",
        transitions as f64 / single,
        "1.00",
        "1.00"
    );
    let rt = super::server_runtime()?;
    let mut one_worker = None;
    for &n in &args.workers {
        let store = PolicyStore::open("memory://")?;
        let job_name = format!("bench-{n}");
        let opened = rt.block_on(open_job(
            &store,
            &job_name,
            &cfg,
            &lib,
            JobKind::Coordinated,
            StartMode::New,
        ))?;
        let opts = JobOptions {
            store_url: store.url().to_string(),
            checkpoint_interval: Duration::from_secs(5),
            ..JobOptions::default()
        };
        let job = Job::new(store, &opened, Model::Coordinated(Arc::clone(&ctx)), opts);
        let serve = ServeOptions {
            listen: "127.0.0.1:0".into(),
            token: "bench".into(),
            tls: None,
            local_workers: n,
            threads: 1,
        };
        let t0 = Instant::now();
        let digest = rt.block_on(local::run(job, opened.manifest, serve, |_| {}))?;
        let wall = t0.elapsed().as_secs_f64();
        if digest != reference {
            bail!("{n} workers gave digest {digest}, the single process {reference}");
        }
        let base = *one_worker.get_or_insert(wall);
        let overhead_ms = if n == 1 {
            format!("{:.3} ms", (wall - single) / tasks as f64 * 1e3)
        } else {
            "-".into()
        };
        println!(
            "{:<18} {wall:<8.2} {:<14.3e} {:<8.2} {:<11.2} {overhead_ms}",
            format!("{n} worker(s) x1"),
            transitions as f64 / wall,
            single / wall,
            base / (n as f64 * wall),
        );
    }
    println!("all digests equal the single-process digest {reference}");
    println!("(efficiency: 1-worker wall / (n x n-worker wall); overhead/task: (1-worker - single) / tasks, incl. the worker's own mesh build)");
    Ok(())
}
