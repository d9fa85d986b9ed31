//! Tests of the evaluation protocol.
use super::*;
use crate::model::config::Config;
use crate::model::state::{JointAction, State};
use crate::num::rng::{Purpose, Stream};
use crate::strategy::closed_loop::initial_condition;
use crate::strategy::closed_loop::{simulate_runs, GreedyStrategy, RandomStrategy};
use crate::strategy::standoff::StandoffStrategy;
use crate::strategy::Strategy;

use crate::model::kernel::quick_test_kernel as setup;

fn small_plan(cfg: &Config) -> EvalPlan {
    let mut p = EvalPlan::from_config(cfg);
    p.runs = 24;
    p.steps = 50;
    p.warmup = 10;
    p.transient_runs = 40;
    p.transient_steps = 12;
    p.sample_steps = 30;
    p.sample_run = 3;
    p.seed = 99;
    p
}

#[test]
fn same_run_index_same_target_path_and_start() {
    let (cfg, k) = setup();
    let standoff = StandoffStrategy::new(&cfg);
    let random = RandomStrategy {
        rolls: k.uav.rolls.clone(),
        seed: 5,
    };
    let a = sample_run(&cfg, &k, &standoff, 7, 4, 60);
    let b = sample_run(&cfg, &k, &random, 7, 4, 60);
    assert_eq!(a.target, b.target, "common random numbers: the same target path");
    assert_eq!(a.uav[0][0], b.uav[0][0]);
    assert_eq!(a.uav[1][0], b.uav[1][0]);
    assert_ne!(a.uav[0], b.uav[0], "different strategies fly differently");
    let c = sample_run(&cfg, &k, &standoff, 7, 5, 60);
    assert_ne!(a.target, c.target, "another run index is another path");
}

#[test]
fn runs_match_simulate_runs_and_the_sample_run() {
    let (cfg, k) = setup();
    let standoff = StandoffStrategy::new(&cfg);
    let random = RandomStrategy {
        rolls: k.uav.rolls.clone(),
        seed: 5,
    };
    let plan = small_plan(&cfg);
    let strategies: [&dyn Strategy; 2] = [&standoff, &random];
    let r = evaluate(&cfg, &k, &strategies, &plan, &|_| {}).unwrap();
    let init = |_: u64, rng: &mut Stream| initial_condition(&cfg, &k.uav.rolls, rng);
    for (s, res) in strategies.iter().zip(&r.strategies) {
        let want = simulate_runs(&k, *s, plan.seed, plan.runs, plan.steps, plan.warmup, &init);
        for (a, b) in res.runs.iter().zip(&want) {
            assert_eq!(a.mean_cost.to_bits(), b.mean_cost.to_bits());
        }
        let alone = sample_run(&cfg, &k, *s, plan.seed, plan.sample_run, plan.sample_steps);
        assert_eq!(res.sample, alone);
        assert_eq!(res.sample.len(), plan.sample_steps + 1);
    }
    assert_eq!(r.strategies[0].sample.target, r.strategies[1].sample.target);
}

#[test]
fn summary_recomputes_from_raw_steps() {
    let (cfg, k) = setup();
    let standoff = StandoffStrategy::new(&cfg);
    let greedy = GreedyStrategy {
        kernel: &k,
        samples: 4,
        seed: 1,
    };
    let mut plan = small_plan(&cfg);
    plan.keep_steps = true;
    plan.cost_threshold = 150.0;
    let strategies: [&dyn Strategy; 2] = [&standoff, &greedy];
    let r = evaluate(&cfg, &k, &strategies, &plan, &|_| {}).unwrap();
    let s = Summary::new(&r);
    for (res, sum) in r.strategies.iter().zip(&s.strategies) {
        let steps = res.steps.as_ref().unwrap();
        assert_eq!(steps.len(), plan.runs);
        let means: Vec<f64> = steps
            .iter()
            .map(|v| v.iter().map(|x| x.cost).sum::<f64>() / v.len() as f64)
            .collect();
        let m = means.iter().sum::<f64>() / means.len() as f64;
        let sd = (means.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (means.len() - 1) as f64).sqrt();
        assert!((m - sum.mean).abs() < 1e-9 * m, "{m} vs {}", sum.mean);
        assert!((sd - sum.std).abs() < 1e-9 * sd);
        let mut all: Vec<f64> = steps.iter().flatten().map(|x| x.cost).collect();
        all.sort_by(f64::total_cmp);
        let n = all.len();
        assert_eq!(n, plan.runs * plan.steady_steps());
        for (p, got) in [(0.98, sum.p98_step), (0.5, sum.p50_step)] {
            let exact = all[nearest_rank(n, p) - 1];
            assert!(
                (got / exact - 1.0).abs() <= COST_BIN_WIDTH,
                "p{p}: histogram {got} vs exact {exact}"
            );
        }
        let over = all.iter().filter(|c| **c > plan.cost_threshold).count();
        assert!((sum.over_threshold_freq - over as f64 / n as f64).abs() < 1e-12);
        let g = steps.iter().flatten().map(|x| x.gamma).sum::<f64>() / n as f64;
        assert!((g.to_degrees() - sum.mean_gamma_deg).abs() < 1e-9);
        let rho1 = steps.iter().flatten().map(|x| x.rho[0]).sum::<f64>() / n as f64;
        assert!((rho1 - sum.mean_rho1).abs() < 1e-9);
    }
    // Paired difference on run index.
    let d: Vec<f64> = r.strategies[0]
        .runs
        .iter()
        .zip(&r.strategies[1].runs)
        .map(|(a, b)| a.mean_cost - b.mean_cost)
        .collect();
    let dm = d.iter().sum::<f64>() / d.len() as f64;
    assert!((dm - s.paired[0].mean).abs() < 1e-9);
    assert_eq!(s.paired[0].baseline, "greedy");

    // Transient: mean and p98 per time from the raw costs.
    for res in &r.strategies {
        let rows = res.transient_costs.as_ref().unwrap();
        let t = &res.transient;
        assert_eq!(t.time.len(), plan.transient_steps + 1);
        for k in 0..plan.transient_steps {
            let mut col: Vec<f64> = rows.iter().map(|r| r[k]).collect();
            let m = col.iter().sum::<f64>() / col.len() as f64;
            col.sort_by(f64::total_cmp);
            let p98 = col[nearest_rank(col.len(), 0.98) - 1];
            assert!((t.mean[k + 1] - m).abs() < 1e-9 * m);
            assert_eq!(t.p98[k + 1], p98);
            assert!(t.p98_lo[k + 1] <= p98 && p98 <= t.p98_hi[k + 1]);
            assert!(t.mean_lo[k + 1] < m && m < t.mean_hi[k + 1]);
        }
    }

    // Figure data: every run and every steady step counted once.
    let fd = FigureData::new(&r);
    for (i, res) in r.strategies.iter().enumerate() {
        let steady = (plan.runs * plan.steady_steps()) as u64;
        let sum: u64 = fd.mean_cost.counts[i].iter().sum::<u64>() + fd.mean_cost.overflow[i];
        assert_eq!(sum, plan.runs as u64);
        let sum: u64 =
            fd.step_cost.counts[i].iter().sum::<u64>() + fd.step_cost.underflow[i] + fd.step_cost.overflow[i];
        assert_eq!(sum, steady);
        assert_eq!(fd.separation.counts[i].iter().sum::<u64>(), steady);
        assert_eq!(fd.ranges[i].hist.total(), steady);
        assert_eq!(fd.samples[i], res.sample);
    }
}

#[test]
fn results_do_not_depend_on_the_thread_count() {
    let (cfg, k) = setup();
    let standoff = StandoffStrategy::new(&cfg);
    let plan = small_plan(&cfg);
    let strategies: [&dyn Strategy; 1] = [&standoff];
    let run = |n| {
        rayon::ThreadPoolBuilder::new()
            .num_threads(n)
            .build()
            .unwrap()
            .install(|| evaluate(&cfg, &k, &strategies, &plan, &|_| {}).unwrap())
    };
    assert_eq!(run(1), run(3));
}

#[test]
fn the_reference_is_the_best_candidate_and_pairs_recompute() {
    let (cfg, k) = setup();
    let plan = small_plan(&cfg);
    let standoff = StandoffStrategy::new(&cfg);
    let random = RandomStrategy {
        rolls: k.uav.rolls.clone(),
        seed: 5,
    };
    let greedy = GreedyStrategy {
        kernel: &k,
        samples: 2,
        seed: 1,
    };
    let r = evaluate(&cfg, &k, &[&greedy, &standoff, &random], &plan, &|_| {}).unwrap();
    let mut s = Summary::new(&r);
    s.set_reference(&r, &["nothing"]);
    assert_eq!(s.reference, None);
    assert!(s.vs_reference.is_empty());
    s.set_reference(&r, &["standoff", "random"]);
    let mean = |n: &str| s.strategies.iter().find(|x| x.name == n).unwrap().mean;
    let best = if mean("standoff") <= mean("random") {
        "standoff"
    } else {
        "random"
    };
    assert_eq!(s.reference.as_deref(), Some(best));
    assert_eq!(s.vs_reference.len(), 2);
    for d in &s.vs_reference {
        assert_eq!(d.baseline, best);
        assert_ne!(d.reference, best);
        // The mean paired difference is the difference of the means.
        assert!((d.mean - (mean(&d.reference) - mean(best))).abs() < 1e-9);
    }
}

#[test]
fn bad_plans_and_lists_are_refused() {
    let (cfg, k) = setup();
    let standoff = StandoffStrategy::new(&cfg);
    let mut plan = small_plan(&cfg);
    plan.runs = 0;
    let e = evaluate(&cfg, &k, &[&standoff], &plan, &|_| {}).unwrap_err();
    assert!(matches!(e, EvalError::Invalid { field: "runs", .. }), "{e}");
    let plan = small_plan(&cfg);
    assert_eq!(
        evaluate(&cfg, &k, &[], &plan, &|_| {}).unwrap_err(),
        EvalError::NoStrategies
    );
    let e = evaluate(&cfg, &k, &[&standoff, &standoff], &plan, &|_| {}).unwrap_err();
    assert_eq!(e, EvalError::DuplicateName("standoff".into()));
}

#[test]
fn log_histogram_quantiles_within_a_bin() {
    let mut h = LogHistogram::new(COST_HIST_LO, COST_HIST_HI, COST_BIN_WIDTH);
    let mut rng = Stream::new(2, Purpose::Test, &[]);
    let mut v: Vec<f64> = (0..20_000)
        .map(|_| 20.0 * crate::num::trig::exp(2.0 * rng.uniform()))
        .collect();
    v.push(0.01);
    v.push(1e9);
    for &x in &v {
        h.add(x);
    }
    assert_eq!((h.underflow, h.overflow, h.total()), (1, 1, v.len() as u64));
    v.sort_by(f64::total_cmp);
    for p in [0.1, 0.5, 0.98] {
        let exact = v[nearest_rank(v.len(), p) - 1];
        assert!(
            (h.quantile(p) / exact - 1.0).abs() < 0.5 * COST_BIN_WIDTH + 1e-12,
            "p{p}"
        );
    }
    assert_eq!(h.quantile(0.0), COST_HIST_LO);
    assert_eq!(h.quantile(1.0), f64::INFINITY);
}

#[test]
fn order_statistic_interval_covers_95_percent() {
    let (l, u) = quantile_ci_ranks(2000, 0.98);
    // Normal approximation: 1960 -+ 1.96 sqrt(2000 * 0.98 * 0.02) = 1960 -+ 12.3.
    assert!(
        (1945..1950).contains(&l) && (1971..1976).contains(&u),
        "({l}, {u})"
    );
    // Monte Carlo coverage of the true 98th percentile of U(0, 1).
    let mut rng = Stream::new(3, Purpose::Test, &[]);
    let (n, trials) = (300, 2000);
    let (l, u) = quantile_ci_ranks(n, 0.98);
    let mut hit = 0;
    for _ in 0..trials {
        let mut x: Vec<f64> = (0..n).map(|_| rng.uniform()).collect();
        x.sort_by(f64::total_cmp);
        if x[l - 1] <= 0.98 && 0.98 < x[u - 1] {
            hit += 1;
        }
    }
    let cover = hit as f64 / trials as f64;
    assert!(cover > 0.93, "coverage {cover}");
    assert_eq!(quantile_ci_ranks(1, 0.98), (1, 1));
}

fn small_agreement() -> AgreementPlan {
    AgreementPlan {
        seed: 31,
        runs: 16,
        warmup: 3,
        every: 2,
        per_run: 3,
        futures: 4,
        horizon: 3,
    }
}

#[test]
fn the_base_as_candidate_keeps_nothing_and_agreement_means_no_regret() {
    let (cfg, k) = setup();
    let base = StandoffStrategy::new(&cfg);
    let plan = small_agreement();
    let r = agreement(&cfg, &k, &base, &base, &plan, &|_| {}).unwrap();
    assert_eq!(r.states, plan.runs * plan.per_run);
    // The candidate is the base: the same verdicts, and none of rollout's gain.
    assert_eq!(r.candidate.agreement, r.base.agreement);
    assert_eq!(r.candidate.regret, r.base.regret);
    assert_eq!(r.gain_kept, 0.0);
    // Standoff is far from rollout on it (145 against 76 m^2 on quick for
    // a one-step lookahead): it must disagree somewhere.
    assert!(r.base.agreement.mean < 1.0 && r.base.regret.mean > 0.0);
    for v in &r.verdicts {
        assert!(v.regret_candidate >= 0.0 && v.regret_base >= 0.0 && v.regret_replica >= 0.0);
        assert_eq!(v.regret_candidate == 0.0, v.candidate == v.best, "{v:?}");
        assert!(plan.decision_steps().any(|d| d == v.step));
    }
}

#[test]
fn agreement_is_reproducible_on_any_thread_count() {
    let (cfg, k) = setup();
    let base = StandoffStrategy::new(&cfg);
    let greedy = GreedyStrategy {
        kernel: &k,
        samples: 4,
        seed: 2,
    };
    let plan = small_agreement();
    let on = |n| {
        rayon::ThreadPoolBuilder::new()
            .num_threads(n)
            .build()
            .unwrap()
            .install(|| agreement(&cfg, &k, &greedy, &base, &plan, &|_| {}).unwrap())
    };
    // Debug text, not ==: a policy that never disagrees has a NaN regret
    // when wrong.
    let a = on(1);
    assert_eq!(format!("{a:?}"), format!("{:?}", on(2)));
    let mut other = plan.clone();
    other.seed += 1;
    let b = agreement(&cfg, &k, &greedy, &base, &other, &|_| {}).unwrap();
    assert_ne!(a.verdicts, b.verdicts, "the seed keys the states and the futures");
}

#[test]
fn an_independent_rollout_scores_like_the_replica() {
    // The candidate is rollout on the same base with c = 0 and its own
    // futures (run ids without the diagnostic's offsets): it is another
    // draw of the replica, so its mean regret must match the replica's.
    // Both are measured on the same states, so their errors are positively
    // correlated and sqrt(se_c^2 + se_r^2) over-states the SE of the
    // difference: 4 of them is a conservative bound (a false failure
    // under 1e-4 for normal means).
    let (cfg, k) = setup();
    let base = StandoffStrategy::new(&cfg);
    let plan = AgreementPlan {
        runs: 40,
        ..small_agreement()
    };
    let cand = crate::strategy::rollout::Rollout::new(&k, &base, plan.rollout()).unwrap();
    let r = agreement(&cfg, &k, &cand, &base, &plan, &|_| {}).unwrap();
    let (c, p) = (r.candidate.regret, r.replica.regret);
    let se = (c.se.powi(2) + p.se.powi(2)).sqrt();
    assert!(
        (c.mean - p.mean).abs() < 4.0 * se,
        "candidate {c:?} replica {p:?}"
    );
    // And it beats its base by rollout's scores, by more than 4 of the
    // same conservative SEs (standoff is far from rollout on it).
    let b = r.base.regret;
    assert!(
        b.mean - c.mean > 4.0 * (b.se.powi(2) + c.se.powi(2)).sqrt(),
        "{b:?} {c:?}"
    );
}

#[test]
fn bad_agreement_plans_name_their_field() {
    let (cfg, k) = setup();
    let base = StandoffStrategy::new(&cfg);
    let ok = small_agreement();
    for (plan, field) in [
        (
            AgreementPlan {
                runs: 1,
                ..ok.clone()
            },
            "runs",
        ),
        (
            AgreementPlan {
                every: 0,
                ..ok.clone()
            },
            "every",
        ),
        (
            AgreementPlan {
                per_run: 0,
                ..ok.clone()
            },
            "per_run",
        ),
        (
            AgreementPlan {
                futures: 1,
                ..ok.clone()
            },
            "futures",
        ),
        (
            AgreementPlan {
                horizon: 0,
                ..ok.clone()
            },
            "horizon",
        ),
    ] {
        match agreement(&cfg, &k, &base, &base, &plan, &|_| {}) {
            Err(EvalError::Invalid { field: f, .. }) => assert_eq!(f, field),
            other => panic!("{field}: {other:?}"),
        }
    }
}

/// A strategy whose domain is a disc of 80 m around the target for UAV 1:
/// the evaluation counts the steady states outside it, per coordinate.
struct Disc<'a>(&'a dyn Strategy);

impl Strategy for Disc<'_> {
    fn name(&self) -> &str {
        "disc"
    }
    fn decide(&self, s: &State, run: u64, step: usize) -> JointAction {
        self.0.decide(s, run, step)
    }
    fn outside_domain(&self, s: &State) -> u8 {
        u8::from(s.uav[0].x.hypot(s.uav[0].y) > 80.0)
    }
}

#[test]
fn states_outside_a_strategys_domain_are_counted_and_warned_about() {
    let (cfg, k) = setup();
    let standoff = StandoffStrategy::new(&cfg);
    let disc = Disc(&standoff);
    let mut plan = small_plan(&cfg);
    plan.keep_steps = true;
    let strategies: [&dyn Strategy; 2] = [&standoff, &disc];
    let r = evaluate(&cfg, &k, &strategies, &plan, &|_| {}).unwrap();
    let (plain, disc) = (&r.strategies[0], &r.strategies[1]);
    let steady = (plan.runs * plan.steady_steps()) as u64;
    assert_eq!(
        plain.outside,
        DomainExits {
            states: steady,
            ..Default::default()
        }
    );
    // Recounted from the kept steps' ranges: the same states.
    let far: u64 = disc
        .steps
        .iter()
        .flatten()
        .flatten()
        .map(|r| u64::from(r.rho[0] > 80.0))
        .sum();
    assert!(
        far > 0 && far < steady,
        "the test needs states on both sides: {far} of {steady}"
    );
    assert_eq!(disc.outside.states, steady);
    assert_eq!(
        (disc.outside.any, disc.outside.by_field),
        (far, [far, 0, 0, 0, 0])
    );
    let summary = Summary::new(&r);
    let share = far as f64 / steady as f64;
    assert_eq!(summary.strategies[1].outside_domain, share);
    assert!(summary.strategies[0].domain_warning().is_none());
    let w = summary.strategies[1].domain_warning().unwrap();
    assert!(
        w.starts_with(&format!(
            "disc: {:.1}% of states are outside its domain (x1 ",
            100.0 * share
        )),
        "{w}"
    );
}
