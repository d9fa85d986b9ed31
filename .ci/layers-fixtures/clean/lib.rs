//! Fake crate root: exempt. Its bare paths and re-exports are not checked.
macro_rules! half_of {
    ($x:expr) => {
        $crate::num::HALF * $x
    };
}

pub mod eval;
pub mod model;
pub mod num;

pub use model::config::Config;
pub use num::HALF;

#[cfg(test)]
mod tests;
