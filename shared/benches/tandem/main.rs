//! Tandem's benchmarks, one binary (one link instead of five, and CI
//! builds it for clippy). Run one module's with a filter on its ids:
//! `cargo bench -p tandem --bench tandem -- kernel/` (see each module).

mod common;
mod kernel;
mod lasso;
mod policy;
mod rollout;
mod uncoordinated;

criterion::criterion_main!(
    kernel::benches,
    lasso::benches,
    policy::benches,
    rollout::benches,
    uncoordinated::benches
);
