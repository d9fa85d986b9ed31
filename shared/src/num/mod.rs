//! Layer `num`, the bottom: named random streams and the elementary
//! functions whose bits do not depend on the machine. Imports nothing of
//! the crate.

pub mod rng;
pub mod trig;
