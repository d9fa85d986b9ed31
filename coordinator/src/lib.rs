//! The Tandem coordinator as a library: the lease table, the job driver
//! and the gRPC service. The `tandem` binary (src/main.rs) is a thin CLI
//! over it and over the worker library, which local mode runs in-process
//! (talking to this coordinator over loopback gRPC, the cluster path).
//!
//! The coordinator never depends on a worker's internals and a worker never
//! depends on the coordinator: they share only `tandem-proto` and the
//! library's task contract.

#![cfg_attr(not(test), deny(clippy::unwrap_used, clippy::expect_used))]

pub mod job;
pub mod lease;
pub mod local;
pub mod service;
