//! Test-only (`#[cfg(test)] mod checks;` in model/config.rs): upward is fine.
use crate::eval::{Probe, WIDTH};
