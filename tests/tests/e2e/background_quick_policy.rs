//! Policy sanity on the `quick` preset: the trained receding-horizon policy
//! must beat a random and a greedy (one-step lookahead) policy on common
//! random numbers, and train to its pinned digest.
//!
//! CI trains quick at K = 4: the same code at quick's sizes (its mesh, 256
//! cells of 1,100 points, roll library, fits; K only sets how many steps
//! there are and how far each simulates), at 10 of quick's 55 simulated
//! periods per point (SPEC 5: step k simulates K - k). The full K = 10
//! preset (about 205 CPU-seconds in this build) is `#[ignore]`d here and
//! run with `cargo test -p tandem-e2e --test e2e -- --ignored` before a
//! change that may move digests (docs/development.md).

use tandem::rmc::policy::Controller;
use tandem::rmc::training::TrainingContext;
use tandem::strategy::closed_loop::{
    initial_condition, simulate_runs, GreedyStrategy, RandomStrategy, RunResult,
};
use tandem::strategy::Strategy;
use tandem::{Config, RollLibrary, RollSet};

/// Mean and standard error of per-run differences `a - b` (paired on the
/// run index: same initial condition, same target path).
fn paired(a: &[RunResult], b: &[RunResult]) -> (f64, f64) {
    let d: Vec<f64> = a.iter().zip(b).map(|(x, y)| x.mean_cost - y.mean_cost).collect();
    let n = d.len() as f64;
    let m = d.iter().sum::<f64>() / n;
    let v = d.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (n - 1.0);
    (m, (v / n).sqrt())
}

fn mean(r: &[RunResult]) -> f64 {
    r.iter().map(|x| x.mean_cost).sum::<f64>() / r.len() as f64
}

/// `tandem train`'s digest of the quick preset since 2026-12-16.
const QUICK_DIGEST: &str = "5eb238ce";
/// quick at K = 4 since 2026-12-16: `tandem bench workers --horizon 4`'s
/// single pass (CHANGELOG.md, "Reference digests").
const QUICK_K4_DIGEST: &str = "7e874277";

/// A rayon pool whose threads run at the lowest CPU priority (nice 19):
/// this test shares its binary with the process tests, which hold
/// `serial()` and time leases in wall time. At nice 19 the training soaks
/// up the cores they leave idle and yields whenever they run, so neither
/// blurs the other's timeouts. Bits do not depend on the pool (SPEC 9).
fn background_pool() -> rayon::ThreadPool {
    rayon::ThreadPoolBuilder::new()
        .num_threads(std::thread::available_parallelism().map_or(2, |n| n.get()))
        .start_handler(|_| {
            // SAFETY: setpriority takes integers only and touches no memory
            // of ours; on Linux `who = 0` with PRIO_PROCESS names the calling
            // thread. A failure leaves the priority as it was (harmless).
            unsafe {
                libc::setpriority(libc::PRIO_PROCESS, 0, 19);
            }
        })
        .build()
        .expect("a rayon pool")
}

#[test]
fn quick_k4_policy_beats_random_and_greedy() {
    background_pool().install(|| quick_policy_body(Some(4), QUICK_K4_DIGEST));
}

#[test]
#[ignore = "trains quick in full (about 205 CPU-seconds): run with --ignored before a change that may move digests"]
fn quick_policy_beats_random_and_greedy() {
    background_pool().install(|| quick_policy_body(None, QUICK_DIGEST));
}

/// Trains quick (at horizon `k` if given), checks its digest against
/// `expected`, then flies it against greedy and random.
fn quick_policy_body(k: Option<usize>, expected: &str) {
    let mut cfg = Config::preset("quick").unwrap();
    if let Some(k) = k {
        cfg.timing.horizon = k;
    }
    let lib = RollLibrary::synthesize(&cfg).unwrap();
    let ctx = TrainingContext::new(&cfg, &lib).unwrap();
    let policy = ctx.backward_pass(&|_| {}, &mut |_, _| {}).unwrap();
    // The default preset's bits (CHANGELOG.md, "Reference digests"): the
    // in-process pass gives `tandem train`'s digest. A change of it is a
    // change of every quick result and must be recorded there.
    let digest = policy.digest();
    assert!(
        digest.starts_with(expected),
        "quick's digest moved (K = {}): {digest}",
        cfg.timing.horizon
    );
    let controller = Controller::from_policy(&policy).unwrap();

    // 400 runs of 6 minutes, the first minute dropped (steady state, SPEC 8
    // shortened for a test). Seed fixed; every strategy sees the same
    // initial conditions and target paths.
    let (runs, steps, warmup, seed) = (400, 180, 30, 7);
    let rolls = RollSet::from_config(&cfg);
    let init = |_: u64, rng: &mut tandem::Stream| initial_condition(&cfg, &rolls, rng);
    let greedy = GreedyStrategy {
        kernel: &ctx.kernel,
        samples: cfg.evaluation.greedy_samples,
        seed,
    };
    let random = RandomStrategy {
        rolls: rolls.clone(),
        seed,
    };
    let strategies: [&dyn Strategy; 3] = [&controller, &greedy, &random];
    let res: Vec<Vec<RunResult>> = strategies
        .iter()
        .map(|s| simulate_runs(&ctx.kernel, *s, seed, runs, steps, warmup, &init))
        .collect();
    let (dg, seg) = paired(&res[0], &res[1]);
    let (dr, ser) = paired(&res[0], &res[2]);
    eprintln!(
        "quick preset, {runs} runs: coordinated {:.1} m^2, greedy {:.1}, random {:.1}; \
         coordinated - greedy = {dg:.1} +- {seg:.1} (se), coordinated - random = {dr:.1} +- {ser:.1}",
        mean(&res[0]),
        mean(&res[1]),
        mean(&res[2])
    );
    // "Clearly beats": the paired difference is negative by more than four
    // standard errors of the paired mean (a one-sided z test at ~3e-5).
    assert!(
        dg + 4.0 * seg < 0.0,
        "not clearly better than greedy: {dg} +- {seg}"
    );
    assert!(
        dr + 4.0 * ser < 0.0,
        "not clearly better than random: {dr} +- {ser}"
    );
}
