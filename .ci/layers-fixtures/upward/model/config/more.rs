//! Test-only (declared `#[cfg(test)] mod more;`): may import anything.
use crate::eval::*;

pub fn w() -> usize {
    WIDTH
}
