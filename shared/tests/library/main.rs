//! The library's integration tests, one binary (one link instead of
//! three): determinism across thread counts, training on small problems,
//! and the decoders' fuzzing.

mod determinism;
mod fuzz;
mod training;
