//! The bottom layer. A child `num::consts` and its parent: the child is
//! imported by the parent, the child imports nothing back (no circle).
pub mod angle;
pub mod consts;

pub use consts::HALF;

/// Like [`crate::eval::WIDTH`], a doc link: not an import.
pub fn twice(x: f64) -> f64 {
    x / consts::HALF
}
