//! Policy evaluation speed at the paper preset.
//!
//! - `decide`: one receding-horizon decision (canonicalise, cell lookup,
//!   clamp, up to 9 quadratics, argmin) — the controller's latency.
//! - `pathwise_k0_task`: one training task at k = 0 (10,000 mesh points x 15
//!   transitions, policy evaluated at every later step): transitions/s/core
//!   of the backward pass's inner loop.
//!
//! Coefficients are random: timing does not depend on their values.
//! Run: `cargo bench -p tandem --bench tandem -- policy/`.

use crate::common::{random_q, random_states};
use criterion::{criterion_group, Criterion, Throughput};
use tandem::rmc::policy::StepQ;
use tandem::rmc::training::{TaskKey, TrainingContext};
use tandem::{Config, Purpose, RollLibrary, Stream};

fn bench(c: &mut Criterion) {
    let cfg = Config::preset("paper").expect("paper preset");
    let lib = RollLibrary::synthesize(&cfg).expect("roll library");
    let ctx = TrainingContext::new(&cfg, &lib).expect("context");
    let mut rng = Stream::new(1, Purpose::Test, &[]);
    let later: Vec<StepQ> = (1..cfg.timing.horizon)
        .map(|k| random_q(k, &ctx, &mut rng))
        .collect();
    let n_states: usize = std::env::var("DECIDE_STATES")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(1024);
    let states = random_states(&ctx, n_states, &mut rng);

    let mut g = c.benchmark_group("policy");
    g.throughput(Throughput::Elements(states.len() as u64));
    g.bench_function("decide_1024_states", |b| {
        b.iter(|| {
            let mut n = 0u32;
            for s in &states {
                n += ctx.eval.decide(&later[0], s).0 .0[0] as u32;
            }
            n
        })
    });
    let mut batch = tandem::StateBatch::with_capacity(states.len());
    for s in &states {
        batch.push(s);
    }
    let mut out = vec![tandem::JointAction([0, 0]); states.len()];
    g.bench_function("decide_all_batch", |b| {
        b.iter(|| ctx.eval.decide_all(&later[0], &batch, &mut out))
    });
    let key = TaskKey {
        k: 0,
        roll_pair: 7,
        slot: 4,
        cell: 11,
    };
    let per_task = (cfg.timing.horizon * cfg.partition.points_per_cell) as u64;
    g.throughput(Throughput::Elements(per_task));
    g.sample_size(10);
    g.bench_function("pathwise_k0_task_transitions", |b| {
        b.iter(|| ctx.simulate(key, &later).expect("task"))
    });
    g.finish();
}

criterion_group!(benches, bench);
