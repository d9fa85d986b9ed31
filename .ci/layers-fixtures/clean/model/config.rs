//! Every decoy of `upward/` (none counts), around real downward imports.
//! Not an import: [`crate::eval::WIDTH`], `super::units`.

use crate::{
    num::{self, consts::{HALF as H, QUOTE}},
    num::consts::TICK,
};
pub(crate) use crate::num::twice;

/* /* nested */ crate::eval::WIDTH */
pub struct Config<'a> {
    pub name: &'a str,
    pub scale: f64,
    pub mode: Mode,
    #[cfg(test)]
    pub probe: crate::eval::Probe,
}

#[derive(Clone, Copy)]
pub enum Mode {
    Half,
    Full,
}

pub const TEXT: &str = "crate::eval::WIDTH, \"super::units\"";
pub const RAW: &str = r##"crate::eval::WIDTH "# still raw"##;
pub const BYTES: &[u8] = b"crate::eval::WIDTH";

impl<'a> Config<'a> {
    #[cfg(test)]
    fn test_only() -> usize {
        crate::eval::WIDTH
    }

    /// A lifetime right next to a char literal `'"'`: the path after it
    /// is real code (a downward edge to `num`).
    pub fn quotes(&'a self) -> usize {
        let q: char = '"';
        'outer: loop {
            break 'outer;
        }
        self.name.matches(q).count() + (crate::num::twice(H) as usize)
    }

    pub fn marks(&self) -> [char; 2] {
        [QUOTE, TICK]
    }

    pub(in crate::model) fn half(&self) -> f64 {
        num::HALF * self.scale
    }
}

/// An inline module: its `super` is this file's module (a self-edge).
pub mod inner {
    use super::*;

    pub fn h(c: &Config) -> f64 {
        c.half()
    }
}

/// Past the inline module, `super` is `model` again: this names
/// `num::angle` (the only import of it).
pub fn wrapped_one() -> f64 {
    super::super::num::angle::wrap(1.0)
}

/// `any(test, ..)` is not test-only: this counts (and is downward).
#[cfg(any(test, feature = "x"))]
pub use crate::num::consts::NL;

#[cfg(all(feature = "x", test))]
use crate::eval::WIDTH;

#[cfg(test)]
mod checks;

#[cfg(test)]
#[allow(unused)]
mod tests {
    use super::*;
    use crate::eval::{Probe, WIDTH};
}
