//! The Tandem coordinator as a library: the lease table, the job driver
//! and the gRPC service. The `tandem` binary (`coordinator/cli`) is a thin
//! CLI over it, over the worker library (local mode runs workers
//! in-process, talking to this coordinator over loopback gRPC, the cluster
//! path) and over the `tandem` library.
//!
//! This crate never links the worker, and a worker never depends on the
//! coordinator: they share only `tandem-proto` and the library's task
//! contract (`.ci/run` checks both with `cargo tree`).

#![cfg_attr(not(test), deny(clippy::unwrap_used, clippy::expect_used))]

pub mod job;
pub mod lease;
pub mod service;
