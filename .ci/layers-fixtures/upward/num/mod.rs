//! The bottom layer: imports nothing of the crate.
pub const HALF: f64 = 0.5;
