//! `tandem train`: the distributed backward pass. This process is the
//! coordinator (gRPC server, lease table, store commits); with
//! `--workers N > 0` it also starts N workers in-process, which talk to it
//! over loopback gRPC exactly as remote `tandem-worker`s do. With
//! `--baseline uncoordinated` the job is SPEC 7's grid value iteration,
//! through the same leases, checkpoints and commits.

use crate::cli::{Baseline, TrainArgs};
use crate::local::{self, ServeOptions};
use anyhow::{anyhow, bail, Context, Result};
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};
use std::sync::Arc;
use std::time::{Duration, Instant};
use tandem::rmc::training::TrainingContext;
use tandem::store::{JobKind, PolicyStore};
use tandem::uncoordinated::UncoordinatedContext;
use tandem::RollLibrary;
use tandem_coordinator::job::{open_job, Job, JobContext, JobOptions, Phase, ResolvedInputs, StartMode};
use tandem_coordinator::lease::LeaseConfig;
use tandem_coordinator::service::TlsFiles;

pub fn run(args: &TrainArgs) -> Result<()> {
    let cfg = super::resolve_config(&args.source)?;
    let job_name = args
        .job
        .clone()
        .unwrap_or_else(|| super::default_job_name(&args.source));
    let store = PolicyStore::open(&args.store.store)?;
    let local = args.workers > 0;
    // Quiet is errors only; log lines (or a cluster's coordinator) the
    // INFO log; the default for local work warnings beside the bar.
    // (The decoupled tables' build, minutes on a large grid, is reported
    // beside the bar too.)
    let default_level = match (args.quiet, args.log_lines || !local) {
        (true, _) => "error",
        (false, true) => "info",
        (false, false) => "warn,tandem_coordinator::job::inputs=info",
    };
    // What the default and --log-lines say on stderr besides the log.
    let say = |line: String| {
        if !args.quiet {
            eprintln!("{line}");
        }
    };
    tandem_worker::init_tracing(args.log_json, default_level);
    let token = match std::env::var(tandem_proto::TOKEN_ENV) {
        Ok(t) if !t.is_empty() => t,
        _ if local => random_token()?,
        _ => bail!("--workers 0: set TANDEM_TOKEN to the token remote workers will present"),
    };
    let tls = match (&args.tls_cert, &args.tls_key) {
        (Some(c), Some(k)) => Some(TlsFiles {
            cert: tandem::num::bounded::read(c, tandem_proto::MAX_PEM_BYTES)
                .with_context(|| format!("--tls-cert {}", c.display()))?,
            key: tandem::num::bounded::read(k, tandem_proto::MAX_PEM_BYTES)
                .with_context(|| format!("--tls-key {}", k.display()))?,
        }),
        _ => None,
    };
    let lib = RollLibrary::for_config(&cfg)?;
    let mode = match (args.resume, args.resume_if_exists) {
        (true, _) => StartMode::Resume,
        (false, true) => StartMode::ResumeIfExists,
        (false, false) => StartMode::New,
    };
    let kind = match args.baseline {
        None => JobKind::Coordinated,
        Some(Baseline::Uncoordinated) => JobKind::Uncoordinated,
    };
    let rt = super::server_runtime()?;
    let listen = args.listen.clone().unwrap_or_else(|| {
        if local {
            "127.0.0.1:0".into()
        } else {
            "0.0.0.0:7070".into()
        }
    });
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    let threads = args
        .threads
        .map(|t| t as usize)
        .unwrap_or_else(|| (cores / (args.workers.max(1) as usize)).max(1));
    let serve_opts = ServeOptions {
        listen,
        token,
        tls,
        local_workers: args.workers,
        threads,
    };
    // Everything that can refuse the start (the TLS material, the listen
    // address) is checked before the job is opened, so a refused start
    // writes nothing: no input blobs, no job lease.
    let listening = rt.block_on(local::listen(&serve_opts))?;
    // The coordinator resolves the job's inputs (decoupled-value features,
    // SPEC 6.1: the baseline job's tables, by content) as it opens it.
    let opened = rt.block_on(open_job(&store, &job_name, &cfg, &lib, kind, mode))?;
    if let Some(d) = &opened.manifest.policy_digest {
        outln!(
            "job {job_name} is complete (manifest {}), policy digest {d}",
            opened.manifest.version
        );
        return Ok(());
    }
    let t0 = Instant::now();
    // A start refused after the job is opened (its context cannot be
    // built) gives the job lease back, so the next start need not wait.
    let context = match build_context(kind, &opened.inputs, t0, &say) {
        Ok(c) => c,
        Err(e) => {
            if let Some(l) = opened.lease.clone() {
                if let Err(r) = rt.block_on(l.release()) {
                    tracing::warn!(error = %r, "could not release the job lease; it expires by itself");
                }
            }
            return Err(e);
        }
    };
    let opts = JobOptions {
        lease: LeaseConfig {
            max_tasks_per_lease: args.lease_tasks as usize,
            lease_ttl: Duration::from_millis(args.lease_ttl_ms),
            lease_max: Duration::from_secs(args.lease_max_s),
            worker_timeout: Duration::from_millis(args.worker_timeout_ms),
            max_attempts: args.max_attempts,
            max_deterministic: 3,
        },
        heartbeat_interval: Duration::from_millis(args.heartbeat_ms),
        checkpoint_interval: Duration::from_millis(args.checkpoint_ms),
        store_url: store.url().to_string(),
    };
    let job = Job::new(store.clone(), &opened, context, opts);
    rt.block_on(async {
        let shown = match (args.quiet, args.log_lines) {
            (true, _) => Shown::Nothing,
            (false, true) => Shown::Lines,
            (false, false) => Shown::Bar,
        };
        let progress = tokio::spawn(show_progress(Arc::clone(&job), shown));
        let result = local::run(Arc::clone(&job), opened.manifest, serve_opts, listening, |url| {
            // Announced on stderr so scripts and tests can find a port-0
            // server (not under --quiet: use --log-lines).
            say(format!("coordinator listening on {url} (job {job_name})"));
        })
        .await;
        progress.abort();
        let _ = progress.await;
        let digest = result?;
        let secs = t0.elapsed().as_secs_f64();
        let (done, _) = job.transitions();
        say(format!(
            "trained {kind} job {job_name} in {secs:.1} s ({:.2e} {}/s) into {}",
            done as f64 / secs.max(1e-9),
            unit(kind),
            store.url()
        ));
        outln!("digest {digest}");
        Ok(())
    })
}

/// The job's context: the mesh and partition, or the uncoordinated grid.
fn build_context(
    kind: JobKind,
    inputs: &ResolvedInputs,
    t0: Instant,
    say: &dyn Fn(String),
) -> Result<JobContext> {
    let (cfg, lib) = (&inputs.config, &inputs.library);
    Ok(match kind {
        JobKind::Coordinated => {
            say("building the stochastic mesh and partition ...".into());
            let ctx = TrainingContext::with_inputs(
                cfg,
                lib,
                inputs.dependencies.decoupled.clone(),
                inputs.dependencies.base.clone(),
            )?;
            say(format!(
                "mesh: {} points, {} cells, {} roll pairs, {} (roll pair, action) combinations; {:.1} s",
                ctx.mesh.len(),
                ctx.n_cells(),
                ctx.roll_pairs().len(),
                ctx.n_combinations(),
                t0.elapsed().as_secs_f64()
            ));
            JobContext::Coordinated(Arc::new(ctx))
        }
        JobKind::Uncoordinated => {
            let ctx = UncoordinatedContext::new(cfg, lib)?;
            say(format!(
                "uncoordinated grid: {} states per altitude ({} computed, mirror mode {:?}), {} chunks per altitude and step, K = {}, N_s = {}",
                ctx.grid.n_states(),
                ctx.computed_states(),
                ctx.mode,
                ctx.n_chunks(),
                ctx.horizon,
                ctx.samples
            ));
            JobContext::uncoordinated(ctx)?
        }
    })
}

/// What `train` shows of its progress on stderr.
#[derive(Clone, Copy, PartialEq, Eq)]
enum Shown {
    /// `--quiet`: nothing.
    Nothing,
    /// `--log-lines`: one line per committed step.
    Lines,
    /// A progress bar with the step lines above it (lines only when
    /// stderr is not a terminal).
    Bar,
}

/// Progress bar, step lines or nothing (see [`Shown`]).
/// What the job's throughput counts.
fn unit(kind: JobKind) -> &'static str {
    match kind {
        JobKind::Coordinated => "transitions",
        JobKind::Uncoordinated => "lookups",
    }
}

async fn show_progress(job: Arc<Job>, shown: Shown) {
    let (done, total) = job.transitions();
    let template = format!(
        "{{msg}} [{{elapsed_precise}}] {{wide_bar}} {{percent}}% {{tps}} {}/s, ETA {{eta}}",
        unit(job.context.kind())
    );
    let bar = ProgressBar::with_draw_target(Some(total), ProgressDrawTarget::stderr());
    if shown != Shown::Bar {
        bar.set_draw_target(ProgressDrawTarget::hidden());
    }
    bar.set_style(
        ProgressStyle::with_template(&template)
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
    let mut steps_seen = job.lock().steps_done;
    // Per-step wall and CPU: the utilisation line says whether the cores
    // were busy through the whole step (local workers run in this process).
    let (mut step_wall, mut step_cpu, mut step_done) = (Instant::now(), super::cpu_seconds(), done);
    // (work, wall seconds) of every step this process saw whole.
    let mut seen: Vec<(f64, f64)> = Vec::new();
    loop {
        tokio::time::sleep(Duration::from_millis(250)).await;
        let s = job.status();
        let (done, _) = job.transitions();
        bar.set_position(done);
        bar.set_message(format!(
            "step {}: {}/{} tasks, {} workers",
            s.step,
            s.tasks_done,
            s.step_tasks,
            s.workers.len()
        ));
        if s.steps_done > steps_seen {
            // Several steps at once (a fast job) are one point of the fit.
            let whole = s.steps_done == steps_seen + 1;
            steps_seen = s.steps_done;
            let (wall, cpu) = (step_wall.elapsed().as_secs_f64(), super::cpu_seconds() - step_cpu);
            let work = done.saturating_sub(step_done);
            let rate = work as f64 / wall.max(1e-9);
            if whole {
                seen.push((work as f64, wall));
            }
            let left = job.step_work().len().saturating_sub(s.steps_done);
            let remaining: Vec<f64> = job.step_work()[..left].iter().map(|&w| w as f64).collect();
            let eta = step_eta(&seen, &remaining, rate);
            let line = format!(
                "committed {} of {} steps (step {:.1} s, {:.2e} {}/s, CPU {:.0}% of {} cores; ETA {:.0} s)",
                s.steps_done,
                s.horizon,
                wall,
                rate,
                unit(job.context.kind()),
                100.0 * cpu / wall.max(1e-9),
                std::thread::available_parallelism().map_or(1, |n| n.get()),
                eta
            );
            (step_wall, step_cpu, step_done) = (Instant::now(), super::cpu_seconds(), done);
            // A hidden bar (--log-lines, or stderr not a terminal: a log
            // file) drops `println`, and the per-step line is what a log
            // needs.
            match shown {
                Shown::Nothing => {}
                _ if bar.is_hidden() => eprintln!("{line}"),
                _ => bar.println(line),
            }
        }
        if matches!(job.lock().phase, Phase::Complete { .. } | Phase::Failed { .. }) {
            break;
        }
    }
    bar.finish_and_clear();
}

/// Seconds left: [`eta_seconds`], or without a fit the remaining work at
/// the last step's `rate`. `+ 0.0` because an empty float sum is -0.0,
/// which printed "ETA -0 s" after the last step.
fn step_eta(seen: &[(f64, f64)], remaining: &[f64], rate: f64) -> f64 {
    eta_seconds(seen, remaining).unwrap_or_else(|| remaining.iter().sum::<f64>() / rate.max(1e-9)) + 0.0
}

/// Seconds the `remaining` steps (their work) will take, predicted from the
/// steps seen whole (work, wall seconds) by the least-squares line
/// `wall = a work + b`; `None` with fewer than two distinct works (the
/// caller then extrapolates the last step's rate).
///
/// A line, not a rate: a coordinated step `k` simulates `(K - k) m`
/// transitions per task, `K - k - 1` of them after a policy decision, and
/// fits once, so its wall is `c_t (K - k) m + c_d (K - k - 1) m + c_fit`,
/// linear in its work with a negative intercept. The last step's rate
/// alone (what this said before) put the paper preset's other 14 steps
/// at 2,395 s after its first (no decisions), where the line through its
/// first four puts them at 3,380 s: the share of decisions grows with
/// every step.
fn eta_seconds(seen: &[(f64, f64)], remaining: &[f64]) -> Option<f64> {
    let n = seen.len() as f64;
    let (mx, my) = seen
        .iter()
        .fold((0.0, 0.0), |(x, y), &(w, t)| (x + w / n, y + t / n));
    let (sxx, sxy) = seen.iter().fold((0.0, 0.0), |(xx, xy), &(w, t)| {
        (xx + (w - mx) * (w - mx), xy + (w - mx) * (t - my))
    });
    // Distinct works, by more than rounding (uncoordinated steps are all
    // alike: their rate is then the whole story).
    if seen.len() < 2 || sxx <= 1e-12 * mx * mx * n {
        return None;
    }
    let a = sxy / sxx;
    let b = my - a * mx;
    // A step never takes negative time; a non-increasing fit (noise on
    // near-equal steps) is no better than the rate.
    if a <= 0.0 {
        return None;
    }
    Some(remaining.iter().map(|&w| (a * w + b).max(0.0)).sum())
}

/// A fresh token for local mode (workers in this process).
fn random_token() -> Result<String> {
    let mut b = [0u8; 16];
    getrandom::fill(&mut b).map_err(|e| anyhow!("cannot draw a token: {e}"))?;
    Ok(hex::encode(b))
}

#[cfg(test)]
mod tests {
    use super::{eta_seconds, step_eta};

    /// Walls made by the model of a coordinated job (per-transition,
    /// per-decision and per-task costs): the line recovers them exactly, where
    /// the last step's rate does not.
    #[test]
    fn eta_follows_a_steps_decisions_not_only_its_transitions() {
        let (horizon, m, tasks) = (15.0, 1e4, 100.0);
        let (c_t, c_d, c_fit) = (1e-7, 2e-7, 1e-3);
        let wall =
            |k: f64| c_t * (horizon - k) * m * tasks + c_d * (horizon - k - 1.0) * m * tasks + c_fit * tasks;
        let work = |k: f64| (horizon - k) * m * tasks;
        let seen = [(work(14.0), wall(14.0)), (work(13.0), wall(13.0))];
        let remaining: Vec<f64> = (0..13).map(|k| work(k as f64)).collect();
        let truth: f64 = (0..13).map(|k| wall(k as f64)).sum();
        let eta = eta_seconds(&seen, &remaining).unwrap();
        assert!((eta - truth).abs() < 1e-9 * truth, "{eta} vs {truth}");
        // The last step's rate says 13% less here (29.25 s of 33.8).
        let by_rate = remaining.iter().sum::<f64>() * seen[1].1 / seen[1].0;
        assert!(by_rate < 0.9 * truth, "{by_rate} vs {truth}");
    }

    #[test]
    fn eta_after_the_last_step_is_zero_not_minus_zero() {
        for seen in [vec![], vec![(10.0, 1.0), (20.0, 3.0)]] {
            assert_eq!(step_eta(&seen, &[], 5.0).to_bits(), 0.0f64.to_bits());
            assert_eq!(format!("{:.0}", step_eta(&seen, &[], 5.0)), "0");
        }
    }

    #[test]
    fn eta_needs_two_distinct_steps_and_a_rising_line() {
        assert_eq!(eta_seconds(&[], &[1.0]), None);
        assert_eq!(eta_seconds(&[(10.0, 1.0)], &[1.0]), None);
        // Equal steps (an uncoordinated job): the rate is the answer.
        assert_eq!(eta_seconds(&[(10.0, 1.0), (10.0, 1.2)], &[10.0]), None);
        // Noise that makes the bigger step the faster one.
        assert_eq!(eta_seconds(&[(10.0, 2.0), (11.0, 1.0)], &[10.0]), None);
        // Never a negative step.
        let e = eta_seconds(&[(10.0, 1.0), (20.0, 3.0)], &[1.0, 30.0]).unwrap();
        assert!((e - 5.0).abs() < 1e-12, "{e}");
    }
}
