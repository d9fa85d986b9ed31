//! Decoys first: none of these is an import. Doc link: [`crate::eval::WIDTH`].
//! The one real upward import is in `quote_width`.

use crate::num::HALF;

/// Sized like [`crate::eval::WIDTH`] (a doc link, not an import).
/* A block comment /* nested: crate::eval::WIDTH */ still a comment:
   crate::eval::width */
pub struct Config<'a> {
    pub name: &'a str,
    #[cfg(test)]
    pub probe: crate::eval::Probe,
    pub scale: f64,
}

#[doc = "crate::eval::WIDTH"]
pub const MESSAGE: &str = "see crate::eval::WIDTH and \"crate::eval::width\"";
pub const RAW: &str = r##"crate::eval::WIDTH "# still raw: crate::eval::WIDTH"##;
pub const BYTES: &[u8] = b"crate::eval::WIDTH";
pub const RAW_BYTES: &[u8] = br"crate::eval::WIDTH";
pub const TICK: char = '\'';

impl<'a> Config<'a> {
    #[cfg(test)]
    fn in_tests_only() -> usize {
        crate::eval::WIDTH
    }

    pub fn half(&self) -> f64 {
        HALF * self.scale
    }
}

/// The hidden upward import: a lexer that takes `'"'` for the start of a
/// string swallows the path that follows it.
pub fn quote_width<'a>(s: &'a str) -> usize {
    let q = '"';
    s.matches(q).count() * crate::eval::WIDTH
}

#[cfg(all(test, feature = "slow"))]
use crate::eval::WIDTH as SLOW_WIDTH;

#[test]
fn a_test_fn_outside_a_test_module() {
    assert!(crate::eval::WIDTH > 0);
}

#[cfg(test)]
mod more;

#[cfg(test)]
#[allow(clippy::all)]
mod tests {
    use super::*;
    use crate::eval::{width, WIDTH};

    #[test]
    fn width_is_positive() {
        assert!(WIDTH > 0 && width(&Config { name: "x", scale: 1.0 }) > 0);
    }
}
