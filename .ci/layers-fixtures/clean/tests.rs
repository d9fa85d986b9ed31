//! The root's test module (declared `#[cfg(test)] mod tests;`): exempt, even
//! though it is outside every layer folder.
use crate::eval::WIDTH;
