//! Layer `num`, the bottom: named random streams and the elementary
//! functions whose bits do not depend on the machine, and the bounded read
//! of a user's file every layer above uses. Imports nothing of the crate.

pub mod bounded;
pub mod rng;
pub mod trig;
