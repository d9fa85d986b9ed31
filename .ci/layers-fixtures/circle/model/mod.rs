//! Declares its children and re-exports nothing: no edge from here.
pub mod a;
pub mod b;
