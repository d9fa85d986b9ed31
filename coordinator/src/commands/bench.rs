//! `tandem bench workers`: throughput of the distributed job with 1, 2, ...
//! in-process workers (one thread each, real loopback gRPC, memory store)
//! against the single-process backward pass on one thread, on the same
//! config, at one or more horizons. For every mode it reports wall time,
//! transitions per second, the process's CPU utilisation over the run
//! (user + system CPU seconds / wall seconds, so 200% is both cores of a
//! 2-core machine busy), speedup and parallel efficiency, and checks every
//! run gives the single-process digest.

use crate::cli::BenchWorkersArgs;
use anyhow::{bail, Result};
use std::sync::Arc;
use std::time::{Duration, Instant};
use tandem::store::{JobKind, PolicyStore};
use tandem::training::TrainingContext;
use tandem::RollLibrary;
use tandem_coordinator::job::{open_job, Job, JobOptions, Model, StartMode};
use tandem_coordinator::local::{self, ServeOptions};

/// This process's CPU time so far (user + system), in seconds.
pub fn cpu_seconds() -> f64 {
    // SAFETY: getrusage only writes the struct it is given, which is a
    // plain C struct for which all-zero bytes are a valid value.
    let mut ru: libc::rusage = unsafe { std::mem::zeroed() };
    // SAFETY: RUSAGE_SELF with a valid pointer to a rusage struct.
    if unsafe { libc::getrusage(libc::RUSAGE_SELF, &mut ru) } != 0 {
        return f64::NAN;
    }
    let t = |tv: libc::timeval| tv.tv_sec as f64 + tv.tv_usec as f64 * 1e-6;
    t(ru.ru_utime) + t(ru.ru_stime)
}

/// Wall and CPU seconds of `f`.
fn timed<T>(f: impl FnOnce() -> Result<T>) -> Result<(T, f64, f64)> {
    let (c0, t0) = (cpu_seconds(), Instant::now());
    let v = f()?;
    Ok((v, t0.elapsed().as_secs_f64(), cpu_seconds() - c0))
}

pub fn workers(args: &BenchWorkersArgs) -> Result<()> {
    if args.workers.is_empty() || args.workers.contains(&0) {
        bail!("--workers: give worker counts of at least 1, e.g. --workers 1,2");
    }
    let base = super::resolve_config(&args.source)?;
    for &h in &args.horizon {
        let mut cfg = base.clone();
        cfg.timing.horizon = h as usize;
        cfg.validate()?;
        horizon(&cfg, &args.workers)?;
    }
    println!("(cpu: process CPU seconds / wall seconds, 100% = one core busy; efficiency: 1-worker wall (or, without a 1-worker run, the single pass's) / (n x n-worker wall); overhead/task: (1-worker - single) / tasks, incl. the worker's own mesh build)");
    Ok(())
}

fn horizon(cfg: &tandem::Config, counts: &[u32]) -> Result<()> {
    let lib = RollLibrary::for_config(cfg)?;
    let ctx = Arc::new(TrainingContext::new(cfg, &lib)?);
    let horizon = cfg.timing.horizon;
    let tasks: usize = (0..horizon).map(|k| ctx.tasks(k).len()).sum();
    let transitions: u64 = (0..horizon).map(|k| ctx.transitions(k)).sum();
    println!(
        "config: horizon {horizon}, {} cells x {} points, {tasks} tasks, {transitions:.3e} transitions",
        ctx.n_cells(),
        cfg.partition.points_per_cell
    );

    let pool = rayon::ThreadPoolBuilder::new().num_threads(1).build()?;
    let (reference, single, single_cpu) = timed(|| {
        Ok(pool
            .install(|| ctx.backward_pass(&|_| {}, &mut |_, _| {}))?
            .digest())
    })?;
    println!("mode               wall_s   transitions/s  cpu    speedup  efficiency  overhead/task");
    println!(
        "single process x1  {single:<8.2} {:<14.3e} {:<6} {:<8} {:<11} -",
        transitions as f64 / single,
        format!("{:.0}%", 100.0 * single_cpu / single),
        "1.00",
        "1.00"
    );
    let rt = super::server_runtime()?;
    let mut one_worker = None;
    for &n in counts {
        let store = PolicyStore::open("memory://")?;
        let job_name = format!("bench-{n}");
        let opened = rt.block_on(open_job(
            &store,
            &job_name,
            cfg,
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
        let (digest, wall, cpu) = timed(|| rt.block_on(local::run(job, opened.manifest, serve, |_| {})))?;
        if digest != reference {
            bail!("{n} workers gave digest {digest}, the single process {reference}");
        }
        // Efficiency against one worker where it ran, else the single pass.
        let base = if n == 1 {
            *one_worker.insert(wall)
        } else {
            one_worker.unwrap_or(single)
        };
        let overhead_ms = if n == 1 {
            format!("{:.3} ms", (wall - single) / tasks as f64 * 1e3)
        } else {
            "-".into()
        };
        println!(
            "{:<18} {wall:<8.2} {:<14.3e} {:<6} {:<8.2} {:<11.2} {overhead_ms}",
            format!("{n} worker(s) x1"),
            transitions as f64 / wall,
            format!("{:.0}%", 100.0 * cpu / wall),
            single / wall,
            base / (n as f64 * wall),
        );
    }
    println!("all digests equal the single-process digest {reference}");
    Ok(())
}
