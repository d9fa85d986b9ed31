//! `tandem bench workers`: throughput of the distributed job with 1, 2, ...
//! local workers (one thread each, real loopback gRPC, memory store)
//! against the single-process backward pass on one thread, on the same
//! config, at one or more horizons. Each mode runs in a fresh child process
//! (this binary with the hidden `--only`): run one after another in one
//! process, the later modes measured up to 14% slow from the heap state the
//! earlier ones left. For every mode it reports wall time,
//! transitions per second, the process's CPU utilisation over the run
//! (user + system CPU seconds / wall seconds, so 200% is both cores of a
//! 2-core machine busy), speedup and parallel efficiency, and checks every
//! run gives the single-process digest.

use crate::cli::{BenchStoreArgs, BenchWorkersArgs, ConfigSource};
use crate::local::{self, ServeOptions};
use anyhow::{anyhow, bail, Context, Result};
use std::sync::Arc;
use std::time::{Duration, Instant};
use tandem::model::config::LIBRARY_CONTENT_PREFIX;
use tandem::rmc::training::TrainingContext;
use tandem::store::{JobKind, Manifest, PolicyStore, MANIFEST_SCHEMA};
use tandem::RollLibrary;
use tandem_coordinator::job::{open_job, resolve_inputs, Dependency, Job, JobContext, JobOptions, StartMode};

/// Iterations of [`reference_seconds`]' loops.
const REFERENCE_ITERS: f64 = 5e7;

/// Seconds of two fixed workloads that share no code with Tandem: one
/// chain of dependent float multiply-adds fed by an integer LCG (latency
/// bound), then eight independent chains (throughput bound: slowed where
/// a busy sibling hyperthread shares the core). How fast this machine is
/// right now: a virtual machine's speed can differ threefold between days
/// (measured here), so a bench's wall times are comparable only between
/// runs with similar references, and a reference that moves between
/// before and after says the machine changed mid-bench.
fn reference_seconds() -> (f64, f64) {
    let t0 = Instant::now();
    let (mut x, mut s) = (0.5f64, 1u64);
    for _ in 0..REFERENCE_ITERS as u64 {
        s = s
            .wrapping_mul(6_364_136_223_846_793_005)
            .wrapping_add(1_442_695_040_888_963_407);
        x = x * 0.999_999 + (s >> 40) as f64 * 1e-12;
    }
    std::hint::black_box((x, s));
    let latency = t0.elapsed().as_secs_f64();
    let t0 = Instant::now();
    let mut xs = [0.5f64; 8];
    for i in 0..REFERENCE_ITERS as u64 {
        let d = std::hint::black_box(i) as f64 * 1e-12;
        for (j, x) in xs.iter_mut().enumerate() {
            *x = *x * 0.999_999 + d * j as f64;
        }
    }
    std::hint::black_box(xs);
    (latency, t0.elapsed().as_secs_f64())
}

/// Entries (u32) of [`memory_reference_ns`]' table: 64 MiB, past any
/// cache of the machines Tandem trains on.
const MEMORY_ENTRIES: usize = 1 << 24;
/// Dependent loads it times.
const MEMORY_LOADS: usize = 2_000_000;

/// Nanoseconds per dependent load from a 64 MiB table in an order no
/// prefetcher predicts (a full-period LCG walk): the machine's memory
/// latency right now. Training reads Q blocks, mesh points and state
/// columns far beyond L2, so on a shared host whose caches or memory are
/// contended it slows where a register-only loop does not.
fn memory_reference_ns() -> f64 {
    let mask = MEMORY_ENTRIES as u64 - 1;
    // i -> (a i + c) mod 2^24 with a = 1 (mod 4) and c odd: one cycle
    // through every entry (Hull-Dobell).
    let table: Vec<u32> = (0..MEMORY_ENTRIES as u64)
        .map(|i| {
            (i.wrapping_mul(0x5851_f42d_4c95_7f2d)
                .wrapping_add(0x1405_7b7e_f767_814f)
                & mask) as u32
        })
        .collect();
    let t0 = Instant::now();
    let mut at = 0u32;
    for _ in 0..MEMORY_LOADS {
        at = table[at as usize];
    }
    std::hint::black_box(at);
    t0.elapsed().as_secs_f64() * 1e9 / MEMORY_LOADS as f64
}

/// Wall and CPU seconds of `f`.
fn timed<T>(f: impl FnOnce() -> Result<T>) -> Result<(T, f64, f64)> {
    let (c0, t0) = (super::cpu_seconds(), Instant::now());
    let v = f()?;
    Ok((v, t0.elapsed().as_secs_f64(), super::cpu_seconds() - c0))
}

pub fn workers(args: &BenchWorkersArgs) -> Result<()> {
    if args.workers.is_empty() || args.workers.contains(&0) {
        bail!("--workers: give worker counts of at least 1, e.g. --workers 1,2");
    }
    let base = super::resolve_config(&bench_source(&args.source))?;
    let horizons = match (&args.horizon[..], &base.iteration) {
        ([], None) => vec![4],
        ([], Some(_)) => vec![1],
        (h, _) => h.to_vec(),
    };
    if let Some(mode) = &args.only {
        let [h] = horizons[..] else {
            bail!("--only runs one horizon; give a single --horizon");
        };
        let mut cfg = base.clone();
        cfg.timing.horizon = h as usize;
        cfg.validate()?;
        let r = run_mode(&cfg, &args.store.store, mode)?;
        outln!(
            "{RESULT} wall={} cpu={} digest={} tasks={} transitions={} cells={} points={}",
            r.wall,
            r.cpu,
            r.digest,
            r.tasks,
            r.transitions,
            r.cells,
            r.points
        );
        return Ok(());
    }
    let before = (reference_seconds(), memory_reference_ns());
    for &h in &horizons {
        let mut cfg = base.clone();
        cfg.timing.horizon = h as usize;
        cfg.validate()?;
        horizon(args, h, &args.workers)?;
    }
    let after = (reference_seconds(), memory_reference_ns());
    outln!(
        "machine reference, before / after the modes (independent of Tandem's code; compare wall times only between runs with similar references): latency {:.3} / {:.3} s ({REFERENCE_ITERS:.0e} dependent multiply-adds), throughput {:.3} / {:.3} s (8 chains of them), memory {:.0} / {:.0} ns per dependent load (64 MiB)",
        before.0 .0, after.0 .0, before.0 .1, after.0 .1, before.1, after.1
    );
    outln!("(each mode ran in a fresh process; cpu: its CPU seconds / wall seconds, 100% = one core busy; efficiency: 1-worker wall (or, without a 1-worker run, the single pass's) / (n x n-worker wall); range: fastest-slowest wall over the rounds; overhead/task: (1-worker - single) / tasks, incl. the worker's own mesh build; single process xN: the in-process pass on N threads, its efficiency against the 1-thread pass: the ceiling N workers can reach here)");
    Ok(())
}

/// Marks the result line of a `--only` child.
const RESULT: &str = "bench-result";

/// One mode's measurement.
struct ModeResult {
    wall: f64,
    cpu: f64,
    digest: String,
    tasks: usize,
    transitions: u64,
    cells: usize,
    points: usize,
}

/// Runs `mode` (`single`: the in-process pass on one thread, `singleN` on
/// N threads; `N`: N local workers of one thread over loopback gRPC) in
/// this process. The jobs the config takes inputs from (a
/// policy-iteration base, feature tables) are read from `inputs_store`,
/// so every mode benches the same tasks that `tandem train` runs.
fn run_mode(cfg: &tandem::Config, inputs_store: &str, mode: &str) -> Result<ModeResult> {
    let lib = RollLibrary::for_config(cfg)?;
    let rt = super::server_runtime()?;
    let names_inputs = Dependency::ALL.iter().any(|d| d.named_in(cfg).is_some());
    // Without inputs from other jobs the user's store is never opened.
    let (cfg, deps) = if names_inputs {
        let inputs = PolicyStore::open(inputs_store)?;
        let r = rt.block_on(resolve_inputs(&inputs, cfg, &lib, JobKind::Coordinated))?;
        // The distributed modes open the job in a memory store: it gets
        // the input blobs the resolved config names by content.
        (r.config, Some((inputs, r.dependencies)))
    } else {
        (cfg.clone(), None)
    };
    let cfg = &cfg;
    let ctx = Arc::new(match &deps {
        Some((_, d)) => TrainingContext::with_inputs(cfg, &lib, d.decoupled.clone(), d.base.clone())?,
        None => TrainingContext::new(cfg, &lib)?,
    });
    let horizon = cfg.timing.horizon;
    let tasks: usize = (0..horizon).map(|k| ctx.tasks(k).len()).sum();
    let transitions: u64 = (0..horizon).map(|k| ctx.transitions(k)).sum();
    // `single` / `singleN`: the in-process pass on 1 / N threads.
    let threads = match mode.strip_prefix("single") {
        Some("") => Some(1),
        Some(n) => Some(
            n.parse::<usize>()
                .ok()
                .filter(|&n| n > 0)
                .ok_or_else(|| anyhow!("--only {mode}: expected `single`, `singleN` or a worker count"))?,
        ),
        None => None,
    };
    let (digest, wall, cpu) = if let Some(threads) = threads {
        let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build()?;
        timed(|| {
            Ok(pool
                .install(|| ctx.backward_pass(&|_| {}, &mut |_, _| {}))?
                .digest())
        })?
    } else {
        let n: u32 = match mode.parse() {
            Ok(n) if n > 0 => n,
            _ => bail!("--only {mode}: expected `single`, `singleN` or a worker count of at least 1"),
        };
        let store = PolicyStore::open("memory://")?;
        if let Some((inputs, _)) = &deps {
            rt.block_on(copy_inputs(inputs, &store, cfg))?;
        }
        let opened = rt.block_on(open_job(
            &store,
            &format!("bench-{n}"),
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
        let job = Job::new(store, &opened, JobContext::Coordinated(Arc::clone(&ctx)), opts);
        let serve = ServeOptions {
            listen: "127.0.0.1:0".into(),
            token: "bench".into(),
            tls: None,
            local_workers: n,
            threads: 1,
        };
        let listening = rt.block_on(local::listen(&serve))?;
        timed(|| rt.block_on(local::run(job, opened.manifest, serve, listening, |_| {})))?
    };
    Ok(ModeResult {
        wall,
        cpu,
        digest,
        tasks,
        transitions,
        cells: ctx.n_cells(),
        points: cfg.partition.points_per_cell,
    })
}

/// Copies the blobs that `cfg` (resolved: inputs named by content) takes
/// from other jobs from `from` into `to`.
async fn copy_inputs(from: &PolicyStore, to: &PolicyStore, cfg: &tandem::Config) -> Result<()> {
    for d in Dependency::ALL {
        let Some(hex) = d
            .named_in(cfg)
            .and_then(|n| n.strip_prefix(LIBRARY_CONTENT_PREFIX))
        else {
            continue;
        };
        let bytes = from
            .get_blob(hex)
            .await
            .with_context(|| format!("{} = {hex}", d.field()))?;
        to.put_blob(&bytes).await?;
    }
    Ok(())
}

/// The benchmark's problem when none is named: `quick`, not the default
/// preset, so that figures and the K = 4 reference digest (`7e874277…`)
/// compare across versions whatever the default becomes.
const BENCH_PRESET: &str = "quick";

fn bench_source(source: &ConfigSource) -> ConfigSource {
    let mut s = source.clone();
    if s.preset.is_none() && s.config.is_none() {
        s.preset = Some(BENCH_PRESET.into());
    }
    s
}

/// Runs one mode in a fresh child process (this binary with `--only`).
fn child(args: &BenchWorkersArgs, h: u64, mode: &str) -> Result<ModeResult> {
    let exe = std::env::current_exe().context("cannot find this program to run a bench mode")?;
    let mut cmd = std::process::Command::new(exe);
    cmd.args(["bench", "workers", "--horizon", &h.to_string(), "--only", mode]);
    let source = bench_source(&args.source);
    if let Some(p) = &source.preset {
        cmd.args(["--preset", p]);
    }
    if let Some(c) = &source.config {
        cmd.arg("--config").arg(c);
    }
    cmd.args(["--store", &args.store.store]);
    let out = cmd
        .stderr(std::process::Stdio::inherit())
        .output()
        .with_context(|| format!("running bench mode {mode}"))?;
    if !out.status.success() {
        bail!("bench mode {mode} at K = {h} failed ({})", out.status);
    }
    let text = String::from_utf8_lossy(&out.stdout);
    let line = text
        .lines()
        .find(|l| l.starts_with(RESULT))
        .ok_or_else(|| anyhow!("bench mode {mode} printed no result line"))?;
    let field = |name: &str| -> Result<&str> {
        line.split_whitespace()
            .find_map(|kv| kv.strip_prefix(name)?.strip_prefix('='))
            .ok_or_else(|| anyhow!("bench mode {mode}: no `{name}` in its result line"))
    };
    let num = |name: &str| -> Result<f64> {
        field(name)?
            .parse::<f64>()
            .map_err(|e| anyhow!("bench mode {mode}: `{name}`: {e}"))
    };
    Ok(ModeResult {
        wall: num("wall")?,
        cpu: num("cpu")?,
        digest: field("digest")?.to_string(),
        tasks: num("tasks")? as usize,
        transitions: num("transitions")? as u64,
        cells: num("cells")? as usize,
        points: num("points")? as usize,
    })
}

/// The median of `v` (the upper one of an even count).
fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v.get(v.len() / 2).copied().unwrap_or(f64::NAN)
}

/// One bench mode: its child-process name and its row label.
struct Mode {
    name: String,
    label: String,
    /// Workers it runs (0 for the in-process pass).
    workers: u32,
    /// Threads or workers: the `n` of its efficiency.
    n: u32,
}

fn horizon(args: &BenchWorkersArgs, h: u64, counts: &[u32]) -> Result<()> {
    let mut modes = vec![Mode {
        name: "single".into(),
        label: "single process x1".into(),
        workers: 0,
        n: 1,
    }];
    for &n in counts {
        modes.push(Mode {
            name: n.to_string(),
            label: format!("{n} worker(s) x1"),
            workers: n,
            n,
        });
        if n > 1 {
            // The same pass in one process on n threads: what the
            // machine gives n threads of this work with no distribution
            // at all (shared caches and memory), the ceiling for n workers.
            modes.push(Mode {
                name: format!("single{n}"),
                label: format!("single process x{n}"),
                workers: 0,
                n,
            });
        }
    }
    // runs[round][mode]: every mode once a round, so each round's ratios
    // compare runs minutes apart, not a whole bench apart.
    let rounds = args.rounds as usize; // at least 1: clap's range
    let mut runs: Vec<Vec<ModeResult>> = Vec::with_capacity(rounds);
    let mut reference: Option<String> = None;
    for _ in 0..rounds {
        let mut round = Vec::with_capacity(modes.len());
        for m in &modes {
            let r = child(args, h, &m.name)?;
            match &reference {
                None => {
                    outln!(
                        "config: horizon {h}, {} cells x {} points, {} tasks, {:.3e} transitions",
                        r.cells,
                        r.points,
                        r.tasks,
                        r.transitions
                    );
                    reference = Some(r.digest.clone());
                }
                Some(d) if *d != r.digest => bail!(
                    "{} gave digest {}, the first single-process run {d}",
                    m.label,
                    r.digest
                ),
                Some(_) => {}
            }
            round.push(r);
        }
        runs.push(round);
    }
    let one_worker = modes.iter().position(|m| m.workers == 1);
    let (tasks, transitions) = (runs[0][0].tasks, runs[0][0].transitions);
    if rounds > 1 {
        outln!("{rounds} rounds: each row is the median over the rounds (range: fastest-slowest wall), its speedup, efficiency and overhead the medians of the rounds' own values");
    }
    outln!(
        "mode               wall_s   range_s        transitions/s  cpu    speedup  efficiency  overhead/task"
    );
    for (i, m) in modes.iter().enumerate() {
        let col = |f: &dyn Fn(&[ModeResult]) -> f64| median(runs.iter().map(|r| f(r)).collect());
        let wall = col(&|r| r[i].wall);
        let (lo, hi) = runs.iter().fold((f64::INFINITY, 0.0f64), |(lo, hi), r| {
            (lo.min(r[i].wall), hi.max(r[i].wall))
        });
        // Efficiency of workers against one worker where it ran, else
        // (and for the in-process rows) against the 1-thread pass.
        let base = match (m.workers, one_worker) {
            (1.., Some(j)) => j,
            _ => 0,
        };
        let overhead = match m.workers {
            1 => format!("{:.3} ms", col(&|r| (r[i].wall - r[0].wall) / tasks as f64 * 1e3)),
            _ => "-".into(),
        };
        outln!(
            "{:<18} {wall:<8.2} {:<14} {:<14.3e} {:<6} {:<8.2} {:<11.2} {overhead}",
            m.label,
            format!("{lo:.2}-{hi:.2}"),
            transitions as f64 / wall,
            format!("{:.0}%", 100.0 * col(&|r| r[i].cpu / r[i].wall)),
            col(&|r| r[0].wall / r[i].wall),
            col(&|r| r[base].wall / (m.n as f64 * r[i].wall)),
        );
    }
    outln!(
        "all digests equal the single-process digest {}",
        reference.unwrap_or_default()
    );
    Ok(())
}

/// `tandem bench store`: a throwaway job with `--manifests` versions (the
/// history a long job's checkpoints leave), then the median time of
/// `latest()` through the job's pointer against listing every manifest
/// (what `latest()` did before the pointer). The job is left in the store
/// under a `bench-store-*` name.
pub fn store(args: &BenchStoreArgs) -> Result<()> {
    let store = PolicyStore::open(&args.store.store)?;
    let rt = super::server_runtime()?;
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos());
    let job = format!("bench-store-{nanos}");
    let blob = tandem::store::sha256_hex(b"bench");
    let manifest = |version: u64| Manifest {
        schema: MANIFEST_SCHEMA,
        job: job.clone(),
        version,
        kind: JobKind::Coordinated,
        config_blob: blob.clone(),
        roll_library_blob: blob.clone(),
        roll_library_hash: String::new(),
        steps: Default::default(),
        policy_blob: None,
        policy_digest: None,
        in_progress: None,
        sizes: Default::default(),
    };
    let n = args.manifests;
    let t0 = Instant::now();
    rt.block_on(async {
        // Versions below the last go in parallel (their pointer writes
        // race; the last commit, alone, leaves the pointer at n).
        let mut set = tokio::task::JoinSet::new();
        for v in 1..n {
            if set.len() >= 32 {
                if let Some(r) = set.join_next().await {
                    r.context("commit task")??;
                }
            }
            let (store, m) = (store.clone(), manifest(v));
            set.spawn(async move { store.commit(&m).await });
        }
        while let Some(r) = set.join_next().await {
            r.context("commit task")??;
        }
        store.commit(&manifest(n)).await?;
        Ok::<_, anyhow::Error>(())
    })?;
    eprintln!(
        "wrote {n} manifests of job {job} in {:.1} s",
        t0.elapsed().as_secs_f64()
    );
    let median = |by_listing: bool| -> Result<f64> {
        let mut t = Vec::with_capacity(args.repeats as usize);
        for _ in 0..args.repeats {
            let t0 = Instant::now();
            let m = rt.block_on(async {
                if by_listing {
                    store.latest_by_listing(&job).await
                } else {
                    store.latest(&job).await
                }
            })?;
            t.push(t0.elapsed().as_secs_f64());
            if m.map(|m| m.version) != Some(n) {
                bail!("latest() did not find version {n}");
            }
        }
        t.sort_by(f64::total_cmp);
        Ok(t[t.len() / 2])
    };
    let pointer = median(false)?;
    let listing = median(true)?;
    outln!("| store | manifests | latest() via pointer | by listing (before) |");
    outln!("|---|---|---|---|");
    outln!(
        "| {} | {n} | {:.1} ms | {:.1} ms |",
        store.url(),
        pointer * 1e3,
        listing * 1e3
    );
    Ok(())
}
