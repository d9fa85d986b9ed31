//! Transitions per second per core of the batched kernel (2 UAVs + target
//! + fused cost), at the paper preset's models.
//!
//! Run: `cargo bench -p tandem --bench tandem -- kernel/`. Criterion reports
//! elements/s: one element = one full transition of one state.

use criterion::{criterion_group, BatchSize, Criterion, Throughput};
use tandem::{
    Config, CostKind, JointAction, Purpose, RollLibrary, State, StateBatch, Stream, StreamKey,
    TransitionKernel, UavRel,
};

fn setup(n: usize) -> (TransitionKernel, StateBatch, Vec<JointAction>, Vec<Stream>) {
    let cfg = Config::preset("paper").expect("paper preset");
    let lib = RollLibrary::synthesize(&cfg).expect("roll library");
    let k = TransitionKernel::new(&cfg, &lib);
    let mut rng = Stream::new(1, Purpose::Test, &[]);
    let mut b = StateBatch::with_capacity(n);
    let mut acts = Vec::with_capacity(n);
    for _ in 0..n {
        let mut u = || {
            let rho = rng.uniform_in(1.0, 175.0);
            let t = rng.uniform_in(-std::f64::consts::PI, std::f64::consts::PI);
            UavRel {
                x: rho * t.cos(),
                y: rho * t.sin(),
                psi: rng.uniform_in(-std::f64::consts::PI, std::f64::consts::PI),
                roll: rng.below(5) as u8,
            }
        };
        let s = State {
            uav: [u(), u()],
            v: rng.uniform_in(4.5, 12.5),
        };
        b.push(&s);
        // Hold the roll: always allowed, and after the step r' = u = r.
        acts.push(JointAction([s.uav[0].roll, s.uav[1].roll]));
    }
    let key = StreamKey::new(2, Purpose::Test, &[]);
    let streams = (0..n as u64).map(|i| key.stream(i)).collect();
    (k, b, acts, streams)
}

fn kernel(c: &mut Criterion) {
    let n = 10_000;
    let (k, b, acts, streams) = setup(n);
    let mut g = c.benchmark_group("kernel");
    g.throughput(Throughput::Elements(n as u64));
    g.bench_function("step_10k_states", |bench| {
        bench.iter_batched_ref(
            || (b.clone(), streams.clone(), vec![0.0; n]),
            |(b, s, costs)| {
                k.step(&mut b.as_mut_slice(), &acts, s, CostKind::Barrier, costs)
                    .expect("valid batch");
            },
            BatchSize::LargeInput,
        )
    });
    g.finish();
}

criterion_group!(benches, kernel);
