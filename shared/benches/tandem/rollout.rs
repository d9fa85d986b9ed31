//! Decision time of the rollout controller (SPEC 7.1) on one core, at its
//! defaults (N = 32 futures, H = 10 periods) and smaller settings, on the
//! quick preset with a coordinated base policy of random coefficients
//! (timing does not depend on their values; a decoupled base is cheaper per
//! base decision). One decision simulates about `|U(r)| N H` transitions.
//! Run: `cargo bench -p tandem --bench tandem -- rollout_decision`.

use crate::common::{random_q, random_states};
use criterion::{criterion_group, Criterion};
use tandem::rmc::policy::Controller;
use tandem::rmc::training::TrainingContext;
use tandem::strategy::rollout::{Rollout, RolloutParams};
use tandem::{Config, Purpose, RollLibrary, Stream};

fn bench(c: &mut Criterion) {
    let cfg = Config::preset("quick").expect("quick preset");
    let lib = RollLibrary::synthesize(&cfg).expect("roll library");
    let ctx = TrainingContext::new(&cfg, &lib).expect("context");
    let mut rng = Stream::new(1, Purpose::Test, &[]);
    let steps: Vec<_> = (0..cfg.timing.horizon)
        .map(|k| random_q(k, &ctx, &mut rng))
        .collect();
    let policy = ctx.policy(steps, Vec::new());
    let base = Controller::from_policy(&policy).expect("controller");
    let states = random_states(&ctx, 64, &mut rng);
    let mut g = c.benchmark_group("rollout_decision");
    g.sample_size(10);
    for (n, h) in [(32, 10), (16, 5), (64, 10)] {
        let params = RolloutParams {
            futures: n,
            horizon: h,
            threshold: 2.0,
            seed: 1,
        };
        let r = Rollout::new(&ctx.kernel, &base, params).expect("params");
        let mut i = 0;
        g.bench_function(format!("N={n},H={h}"), |b| {
            b.iter(|| {
                i = (i + 1) % states.len();
                r.decide_full(&states[i], i as u64, 0).action
            })
        });
    }
    g.finish();
}

criterion_group!(benches, bench);
