//! Same seed, same bits, whatever the thread count (SPEC 9).
//!
//! A batch is advanced 15 steps on rayon pools of 1, 2 and 3 threads, with
//! different chunk sizes; states and costs must agree bit for bit.

use rayon::prelude::*;
use tandem::{
    Config, CostKind, JointAction, Purpose, RollLibrary, RollSet, State, StateBatch, Stream, StreamKey,
    TransitionKernel, UavRel,
};

fn initial(n: usize, rolls: &RollSet) -> StateBatch {
    let mut rng = Stream::new(42, Purpose::Test, &[]);
    let mut b = StateBatch::with_capacity(n);
    for _ in 0..n {
        let mut u = || UavRel {
            x: rng.uniform_in(-150.0, 150.0),
            y: rng.uniform_in(-150.0, 150.0),
            psi: rng.uniform_in(-std::f64::consts::PI, std::f64::consts::PI),
            roll: rng.below(rolls.len()) as u8,
        };
        let s = State {
            uav: [u(), u()],
            v: rng.uniform_in(4.5, 12.5),
        };
        b.push(&s);
    }
    b
}

/// A deterministic action rule: steer each roll one notch toward the side
/// the target is on (depends only on the state, like a policy would).
fn action(s: &State, rolls: &RollSet) -> JointAction {
    let pick = |u: &UavRel| {
        let want = if u.y * u.psi.cos() - u.x * u.psi.sin() > 0.0 {
            u.roll.saturating_sub(1)
        } else {
            u.roll + 1
        };
        if rolls.is_allowed(u.roll, want) {
            want
        } else {
            u.roll
        }
    };
    JointAction([pick(&s.uav[0]), pick(&s.uav[1])])
}

fn run(threads: usize, chunk: usize) -> (Vec<u64>, Vec<u64>) {
    let cfg = Config::preset("quick").unwrap();
    let lib = RollLibrary::synthesize(&cfg).unwrap();
    let k = TransitionKernel::new(&cfg, &lib);
    let rolls = RollSet::from_config(&cfg);
    let n = 20_000;
    let mut batch = initial(n, &rolls);
    let key = StreamKey::new(cfg.seed, Purpose::Test, &[7]);
    let mut streams: Vec<Stream> = (0..n as u64).map(|i| key.stream(i)).collect();
    let mut total = vec![0.0f64; n];
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .unwrap();
    pool.install(|| {
        for _ in 0..15 {
            let actions: Vec<JointAction> = (0..n).map(|i| action(&batch.get(i), &rolls)).collect();
            let mut costs = vec![0.0f64; n];
            batch
                .chunks_mut(chunk)
                .into_par_iter()
                .zip(streams.par_chunks_mut(chunk))
                .zip(costs.par_chunks_mut(chunk))
                .zip(actions.par_chunks(chunk))
                .for_each(|(((mut states, s), c), a)| {
                    k.step(&mut states, a, s, CostKind::Barrier, c).unwrap();
                });
            for (t, c) in total.iter_mut().zip(&costs) {
                *t += c;
            }
        }
    });
    let mut bits: Vec<u64> = Vec::new();
    for i in 0..n {
        let s = batch.get(i);
        for x in s.chi() {
            bits.push(x.to_bits());
        }
        bits.push(s.uav[0].roll as u64 | (s.uav[1].roll as u64) << 8);
    }
    (bits, total.iter().map(|c| c.to_bits()).collect())
}

#[test]
fn same_bits_on_one_two_and_three_threads() {
    let reference = run(1, 20_000);
    assert_eq!(run(2, 512), reference);
    assert_eq!(run(3, 1_000), reference);
}

#[test]
fn roll_library_and_digest_do_not_depend_on_threads() {
    let cfg = Config::preset("quick").unwrap();
    let a = RollLibrary::synthesize(&cfg).unwrap().content_hash();
    let pool = rayon::ThreadPoolBuilder::new().num_threads(2).build().unwrap();
    let b = pool.install(|| RollLibrary::synthesize(&cfg).unwrap().content_hash());
    assert_eq!(a, b);
}
