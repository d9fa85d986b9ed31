//! `tandem bench decide`: decision time as a distribution (issue 28). Each
//! strategy decides on the same states (a closed-loop run of the decoupled
//! policy), one decision at a time on this thread, pinned to one core;
//! first with the machine otherwise idle, then with a spinning thread
//! pinned to another core. Rollout runs with no budget and with budgets
//! from a tenth of its unlimited median time up to that median, reporting
//! the futures each budget reached (evaluate with `--rollout-futures` at
//! that count: the decision from a count is the same bits as a budgeted
//! one that reached it) and the overruns.

use crate::cli::BenchDecideArgs;
use anyhow::{bail, Context, Result};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};
use tandem::model::state::State;
use tandem::rmc::policy::Controller;
use tandem::strategy::closed_loop::{initial_condition, run_closed_loop, run_stream};
use tandem::strategy::rollout::Rollout;
use tandem::strategy::Strategy;
use tandem::TransitionKernel;

/// The CPUs this process may run on.
fn allowed_cpus() -> Vec<usize> {
    // SAFETY: `set` is a plain bit set owned by this frame, zeroed before
    // the call; `sched_getaffinity` writes at most `size_of::<cpu_set_t>()`
    // bytes into it, the size passed.
    unsafe {
        let mut set: libc::cpu_set_t = std::mem::zeroed();
        if libc::sched_getaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &mut set) != 0 {
            return Vec::new();
        }
        (0..libc::CPU_SETSIZE as usize)
            .filter(|&c| libc::CPU_ISSET(c, &set))
            .collect()
    }
}

/// Pins the calling thread to `cpu`.
fn pin_to(cpu: usize) -> Result<()> {
    // SAFETY: as in `allowed_cpus`: a zeroed set owned by this frame, one
    // bit set below CPU_SETSIZE (checked), its exact size passed; pid 0
    // is the calling thread.
    let rc = unsafe {
        let mut set: libc::cpu_set_t = std::mem::zeroed();
        if cpu >= libc::CPU_SETSIZE as usize {
            bail!(
                "--core {cpu}: beyond the {} CPUs an affinity set holds",
                libc::CPU_SETSIZE
            );
        }
        libc::CPU_SET(cpu, &mut set);
        libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &set)
    };
    if rc != 0 {
        bail!("cannot pin to CPU {cpu}: {}", std::io::Error::last_os_error());
    }
    Ok(())
}

/// p50, p99, p99.9 and max of `ns` (nearest rank), in ms.
fn quantiles(mut ns: Vec<u64>) -> [f64; 4] {
    ns.sort_unstable();
    let n = ns.len().max(1);
    let at = |p: f64| {
        ns.get(((p * n as f64).ceil() as usize).clamp(1, n) - 1)
            .copied()
            .unwrap_or(0) as f64
            / 1e6
    };
    [at(0.5), at(0.99), at(0.999), at(1.0)]
}

/// One row of the table.
struct Row {
    label: String,
    q: [f64; 4],
    /// Futures per action: min, median, max (rollout only).
    futures: Option<[usize; 3]>,
    /// Decisions over the budget, with the budget (budgeted rollout only).
    overruns: Option<(usize, f64)>,
}

fn print_rows(condition: &str, n: usize, rows: &[Row]) {
    outln!("{condition}: {n} decisions per strategy");
    outln!("strategy                          p50_ms    p99_ms    p99.9_ms  max_ms    futures(min/med/max)  overruns");
    for r in rows {
        let f = r.futures.map_or("-".into(), |[a, b, c]| format!("{a}/{b}/{c}"));
        let o = r
            .overruns
            .map_or("-".into(), |(k, b)| format!("{k} over {b:.3} ms"));
        outln!(
            "{:<33} {:<9.4} {:<9.4} {:<9.4} {:<9.4} {f:<21} {o}",
            r.label,
            r.q[0],
            r.q[1],
            r.q[2],
            r.q[3]
        );
    }
}

/// Times `decide` on every state.
fn time_each(states: &[State], mut decide: impl FnMut(usize, &State)) -> Vec<u64> {
    states
        .iter()
        .enumerate()
        .map(|(i, s)| {
            let t = Instant::now();
            decide(i, s);
            t.elapsed().as_nanos() as u64
        })
        .collect()
}

/// Every strategy on `states`; rollout's budgets from `fractions` of its
/// unlimited median (measured in this condition).
fn run_condition(
    states: &[State],
    fitted: &Controller,
    decoupled: &dyn Strategy,
    rollout: &Rollout<'_>,
    fractions: &[f64],
) -> Vec<Row> {
    let plain = |label: &str, ns: Vec<u64>| Row {
        label: label.into(),
        q: quantiles(ns),
        futures: None,
        overruns: None,
    };
    let mut rows = vec![
        plain(
            "fitted (coordinated)",
            time_each(states, |i, s| {
                std::hint::black_box(Strategy::decide(fitted, s, 0, i));
            }),
        ),
        plain(
            "decoupled",
            time_each(states, |i, s| {
                std::hint::black_box(decoupled.decide(s, 0, i));
            }),
        ),
    ];
    let run_rollout = |label: String, budget: Option<Duration>| {
        let mut futures = Vec::with_capacity(states.len());
        let ns = time_each(states, |i, s| {
            let d = rollout.decide_anytime(s, 0, i, budget);
            futures.push(d.futures);
        });
        let overruns = budget.map(|b| {
            (
                ns.iter().filter(|&&t| t > b.as_nanos() as u64).count(),
                b.as_secs_f64() * 1e3,
            )
        });
        futures.sort_unstable();
        let f = [
            futures.first().copied().unwrap_or(0),
            futures.get(futures.len() / 2).copied().unwrap_or(0),
            futures.last().copied().unwrap_or(0),
        ];
        Row {
            label,
            q: quantiles(ns),
            futures: Some(f),
            overruns,
        }
    };
    let p = rollout.params();
    let unlimited = run_rollout(
        format!("rollout(decoupled) N {} H {}", p.futures, p.horizon),
        None,
    );
    let median_ms = unlimited.q[0];
    rows.push(unlimited);
    for &f in fractions {
        let b = Duration::from_secs_f64(median_ms * f / 1e3);
        rows.push(run_rollout(format!("  budget {:.0}% of p50", f * 100.0), Some(b)));
    }
    rows
}

pub fn decide(args: &BenchDecideArgs) -> Result<()> {
    if args
        .fractions
        .iter()
        .any(|f| !(f.is_finite() && *f > 0.0 && *f <= 1.0))
    {
        bail!("--budget-fractions: give fractions in (0, 1] of the unlimited median, e.g. 0.1,0.25,0.5");
    }
    let (_, policy, lib) = super::policy::load_job(&args.store.store, &args.job)?;
    let cfg = &policy.config;
    let kernel = TransitionKernel::new(cfg, &lib);
    let fitted = Controller::from_policy(&policy)?;
    let decoupled = super::eval::uncoordinated_strategy(
        &args.store.store,
        "--uncoordinated",
        &args.uncoordinated,
        cfg,
        "decoupled".into(),
    )?;
    let params = args.rollout_params.params(args.seed)?;
    let rollout = Rollout::new(&kernel, decoupled.as_ref(), params)?;
    // The states: a closed-loop run of the decoupled policy, the states a
    // deployed controller sees (after the run's first period).
    let mut rng = run_stream(args.seed, 0, 0);
    let s0 = initial_condition(cfg, &kernel.uav.rolls, &mut rng);
    let mut states: Vec<State> = Vec::with_capacity(args.decisions as usize);
    let n = args.decisions as usize;
    run_closed_loop(&kernel, decoupled.as_ref(), &mut rng, 0, s0, n, None, &mut |v| {
        states.push(*v.state)
    });

    let cpus = allowed_cpus();
    let core = match args.core {
        Some(c) if cpus.contains(&c) => c,
        Some(c) => bail!("--core {c}: this process may run on CPUs {cpus:?}"),
        None => *cpus.last().context("no CPU in this process's affinity set")?,
    };
    pin_to(core)?;
    outln!(
        "pinned to CPU {core} of {cpus:?}; job {}, decoupled {}, rollout N {} H {} c {}",
        args.job,
        args.uncoordinated,
        params.futures,
        params.horizon,
        params.threshold
    );
    let rows = run_condition(&states, &fitted, decoupled.as_ref(), &rollout, &args.fractions);
    print_rows("idle", states.len(), &rows);

    match cpus.iter().find(|&&c| c != core) {
        None => outln!("loaded: skipped, no other CPU to saturate"),
        Some(&other) => {
            let stop = Arc::new(AtomicBool::new(false));
            let spinner = {
                let stop = Arc::clone(&stop);
                std::thread::spawn(move || {
                    let pinned = pin_to(other);
                    let mut x = 1u64;
                    while !stop.load(Ordering::Relaxed) {
                        for _ in 0..1024 {
                            x = std::hint::black_box(
                                x.wrapping_mul(6_364_136_223_846_793_005).wrapping_add(1),
                            );
                        }
                    }
                    pinned
                })
            };
            let rows = run_condition(&states, &fitted, decoupled.as_ref(), &rollout, &args.fractions);
            stop.store(true, Ordering::Relaxed);
            match spinner.join() {
                Ok(r) => r.context("the spinning thread")?,
                Err(_) => bail!("the spinning thread panicked"),
            }
            print_rows(&format!("loaded (CPU {other} spinning)"), states.len(), &rows);
        }
    }
    outln!("(one decision at a time on the pinned CPU; nearest-rank quantiles; overruns: decisions longer than the budget; futures: per action, a budgeted decision replays from its count: evaluate a budget's quality with `tandem eval --rollout-futures COUNT`)");
    Ok(())
}
