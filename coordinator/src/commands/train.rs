//! `tandem train`: the backward pass on this machine (rayon threads), with
//! every finished step committed to the policy store as a new manifest.

use crate::cli::TrainArgs;
use anyhow::{bail, Context, Result};
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};
use std::collections::BTreeMap;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Instant;
use tandem::policy::{config_hash, StepBlob, StepQ};
use tandem::store::{Manifest, PolicyStore, MANIFEST_SCHEMA};
use tandem::training::TrainingContext;
use tandem::{Config, RollLibrary};

pub fn run(args: &TrainArgs) -> Result<()> {
    let cfg = super::resolve_config(&args.source)?;
    let job = args
        .job
        .clone()
        .unwrap_or_else(|| super::default_job_name(&args.source));
    let store = PolicyStore::open(&args.store.store)?;
    let rt = super::runtime()?;
    let lib = RollLibrary::for_config(&cfg)?;
    let config_toml = cfg.to_toml();
    let lib_csv = lib.to_csv();

    let pool = {
        let mut b = rayon::ThreadPoolBuilder::new();
        if let Some(n) = args.threads {
            b = b.num_threads(n as usize);
        }
        b.build().context("cannot start the worker threads")?
    };

    // Job inputs first, so a manifest never names a blob that is not there.
    let (config_blob, roll_library_blob) = rt.block_on(async {
        Ok::<_, anyhow::Error>((
            store.put_blob(config_toml.as_bytes()).await?,
            store.put_blob(lib_csv.as_bytes()).await?,
        ))
    })?;
    let latest = rt.block_on(store.latest(&job))?;
    let mut manifest = match (latest, args.resume) {
        // Same inputs, already complete: nothing to do (re-running the
        // README's command is harmless). Anything else needs a decision.
        (Some(m), false)
            if m.policy_digest.is_some()
                && m.config_blob == config_blob
                && m.roll_library_blob == roll_library_blob =>
        {
            m
        }
        (Some(m), false) => bail!(
            "job `{job}` already exists in {} (manifest version {}, {}); pass --resume to continue it or choose another --job",
            store.url(),
            m.version,
            if m.policy_digest.is_some() { "complete, other inputs" } else { "in progress" }
        ),
        (None, true) => bail!("--resume: job `{job}` not found in {}", store.url()),
        (Some(m), true) => {
            check_resume(&m, &cfg, &config_blob, &roll_library_blob, &lib, &store, &rt)?;
            m
        }
        (None, false) => Manifest {
            schema: MANIFEST_SCHEMA,
            job: job.clone(),
            version: 0,
            config_blob,
            roll_library_blob,
            roll_library_hash: lib.content_hash(),
            steps: BTreeMap::new(),
            policy_blob: None,
            policy_digest: None,
        },
    };
    if let Some(d) = &manifest.policy_digest {
        println!(
            "job {job} is complete (manifest {}), policy digest {d}",
            manifest.version
        );
        return Ok(());
    }

    eprintln!("building the stochastic mesh and partition ...");
    let t0 = Instant::now();
    let ctx = pool.install(|| TrainingContext::new(&cfg, &lib))?;
    let horizon = cfg.timing.horizon;
    let (n_rp, n_cells) = (ctx.roll_pairs().len(), ctx.n_cells());
    eprintln!(
        "mesh: {} points, {} cells, {} roll pairs, {} (roll pair, action) combinations; {:.1} s",
        ctx.mesh.len(),
        n_cells,
        n_rp,
        ctx.n_combinations(),
        t0.elapsed().as_secs_f64()
    );

    // Steps committed earlier (resume).
    let mut steps: BTreeMap<usize, StepBlob> = BTreeMap::new();
    for (&k, hex) in &manifest.steps {
        let bytes = rt.block_on(store.get_blob(hex))?;
        let b = StepBlob::from_bytes(&bytes, k, n_rp, n_cells)
            .with_context(|| format!("step {k} of job `{job}` (blob {hex})"))?;
        steps.insert(k, b);
    }
    let done: u64 = steps.keys().map(|&k| ctx.transitions(k)).sum();
    let total: u64 = (0..horizon).map(|k| ctx.transitions(k)).sum();

    let bar = ProgressBar::with_draw_target(Some(total), ProgressDrawTarget::stderr());
    if args.quiet {
        bar.set_draw_target(ProgressDrawTarget::hidden());
    }
    bar.set_style(
        ProgressStyle::with_template(
            "{msg} [{elapsed_precise}] {wide_bar} {percent}% {tps} transitions/s, ETA {eta}",
        )
        .map(|st| {
            st.with_key(
                "tps",
                |s: &indicatif::ProgressState, w: &mut dyn std::fmt::Write| {
                    let _ = write!(w, "{:.2e}", s.per_sec());
                },
            )
        })
        .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    bar.set_position(done);
    let counter = AtomicU64::new(done);
    let started = Instant::now();
    for k in (0..horizon).rev() {
        if steps.contains_key(&k) {
            continue;
        }
        let n_tasks = ctx.tasks(k).len();
        let tasks_done = AtomicU64::new(0);
        bar.set_message(format!("step {k}: 0/{n_tasks} tasks"));
        let later: Vec<StepQ> = ((k + 1)..horizon)
            .map(|t| steps.get(&t).map(|b| b.q.clone()))
            .collect::<Option<_>>()
            .context("internal: a later step is missing")?;
        let progress = |n: u64| {
            let c = counter.fetch_add(n, Ordering::Relaxed) + n;
            let t = tasks_done.fetch_add(1, Ordering::Relaxed) + 1;
            bar.set_message(format!("step {k}: {t}/{n_tasks} tasks"));
            bar.set_position(c);
        };
        let (q, summary) = pool.install(|| ctx.run_step(k, &later, &progress))?;
        let blob = StepBlob { q, summary };
        let hex = rt.block_on(store.put_blob(&blob.to_bytes()?))?;
        manifest.version += 1;
        manifest.steps.insert(k, hex);
        rt.block_on(store.commit(&manifest))?;
        let s = &blob.summary;
        let line = format!(
            "step {k:2}: {} fits, R^2 mean {:.3} min {:.3}, non-zeros {:.1}, residual sd {:.1} (manifest {})",
            s.fits, s.mean_r2, s.min_r2, s.mean_nnz, s.mean_resid_sd, manifest.version
        );
        if args.quiet {
            eprintln!("{line}");
        } else {
            bar.println(line);
        }
        steps.insert(k, blob);
    }
    bar.finish_and_clear();

    let (qs, summaries) = steps.into_values().map(|b| (b.q, b.summary)).unzip();
    let policy = ctx.policy(qs, summaries);
    let digest = policy.digest();
    let hex = rt.block_on(store.put_blob(&policy.to_bytes()?))?;
    manifest.version += 1;
    manifest.policy_blob = Some(hex);
    manifest.policy_digest = Some(digest.clone());
    rt.block_on(store.commit(&manifest))?;
    let secs = started.elapsed().as_secs_f64();
    let sim = (counter.load(Ordering::Relaxed) - done) as f64;
    eprintln!(
        "trained job {job} in {secs:.1} s ({:.2e} transitions/s) into {}",
        sim / secs.max(1e-9),
        store.url()
    );
    println!("digest {digest}");
    Ok(())
}

/// A resume must use exactly the inputs the job started with.
fn check_resume(
    m: &Manifest,
    cfg: &Config,
    config_blob: &str,
    roll_library_blob: &str,
    lib: &RollLibrary,
    store: &PolicyStore,
    rt: &tokio::runtime::Runtime,
) -> Result<()> {
    if m.config_blob != config_blob {
        let old = rt.block_on(store.get_blob(&m.config_blob))?;
        let old = Config::from_toml_str(&String::from_utf8_lossy(&old), "stored config")?;
        let diff = old.diff(cfg).join("; ");
        bail!(
            "--resume: the config differs from the one job `{}` started with ({diff}); config hash {} vs {}",
            m.job,
            config_hash(&old),
            config_hash(cfg)
        );
    }
    if m.roll_library_blob != roll_library_blob || m.roll_library_hash != lib.content_hash() {
        bail!(
            "--resume: the roll library differs from the one job `{}` started with (hash {} vs {})",
            m.job,
            m.roll_library_hash,
            lib.content_hash()
        );
    }
    Ok(())
}
