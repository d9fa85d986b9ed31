//! Throughput of the uncoordinated baseline's value iteration: (state,
//! action, sample) lookups per second per core for one task at the paper
//! grid (SPEC 7).
//!
//! Run: `cargo bench -p tandem --bench tandem -- uncoordinated/`. Criterion
//! reports elements/s: one element = one sampled successor of one grid
//! state under one action, mapped to the grid and looked up in `V_{k+1}`.
//! Paper-size time on `c` cores ~ `2 * K * lookups_per_step / (c * rate)`.

use criterion::{criterion_group, Criterion, Throughput};
use tandem::uncoordinated::{run_chunk, UncoordinatedContext, UncoordinatedTask};
use tandem::{Config, RollLibrary};

fn uncoordinated(c: &mut Criterion) {
    let cfg = Config::preset("paper").expect("paper preset");
    let lib = RollLibrary::synthesize(&cfg).expect("roll library");
    let ctx = UncoordinatedContext::new(&cfg, &lib).expect("context");
    let v_next = ctx.terminal(0).expect("terminal table");
    // A chunk from the middle of the grid: every roll, mid speeds.
    let task = UncoordinatedTask {
        altitude: 0,
        k: ctx.horizon - 1,
        chunk: ctx.n_chunks() / 2,
    };
    let lookups = ctx.lookups(task.chunk);
    eprintln!(
        "uncoordinated: {} states computed per step of {} ({:?}), {} chunks, {lookups} lookups in the benchmarked chunk, {} per step and altitude",
        ctx.computed_states(),
        ctx.grid.n_states(),
        ctx.mode,
        ctx.n_chunks(),
        ctx.lookups_per_step(),
    );
    let mut g = c.benchmark_group("uncoordinated");
    g.sample_size(10);
    g.throughput(Throughput::Elements(lookups));
    g.bench_function("run_chunk_paper", |b| {
        b.iter(|| run_chunk(&ctx, task, &v_next).expect("valid task"))
    });
    g.finish();
    // On a shared machine wall time understates the kernel: also report
    // lookups per second of this thread's CPU time (Linux only).
    if let Some(t0) = thread_cpu_ns() {
        let reps = 3;
        for _ in 0..reps {
            run_chunk(&ctx, task, &v_next).expect("valid task");
        }
        if let Some(t1) = thread_cpu_ns() {
            let secs = (t1 - t0) as f64 * 1e-9;
            eprintln!(
                "uncoordinated: {:.3e} lookups per CPU second ({reps} runs, {secs:.2} s CPU)",
                (reps as u64 * lookups) as f64 / secs
            );
        }
    }
}

/// CPU time of the calling thread, ns (`/proc/thread-self/schedstat`).
fn thread_cpu_ns() -> Option<u64> {
    std::fs::read_to_string("/proc/thread-self/schedstat")
        .ok()?
        .split_whitespace()
        .next()?
        .parse()
        .ok()
}

criterion_group!(benches, uncoordinated);
