//! A sibling import (same layer, no circle) and a glob import.
use super::config::{Config, Mode};
use crate::num::consts::*;

pub fn scaled(c: &Config) -> f64 {
    match c.mode {
        Mode::Half => HALF * c.scale,
        Mode::Full => c.scale,
    }
}
