//! Fake crate root: declares the layers, re-exports (exempt from the check).
pub mod eval;
pub mod model;
pub mod num;

pub use model::config::Config;
