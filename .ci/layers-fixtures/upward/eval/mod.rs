//! The top layer: may import everything below it.
use crate::model::config::Config;

pub const WIDTH: usize = 80;

pub fn width(_c: &Config) -> usize {
    WIDTH
}
