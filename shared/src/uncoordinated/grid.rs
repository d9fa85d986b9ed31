//! The single-UAV state grid (SPEC 7): its shape from the config, index
//! order, and the nearest grid point of a state.

use crate::model::config::Config;
use crate::model::state::UavRel;
use crate::num::trig::round_even;
use crate::num::trig::wrap_angle;
use serde::{Deserialize, Serialize};
use std::f64::consts::{PI, TAU};

/// The state grid. A state index is
/// `(((speed * headings + heading) * rolls + roll) * side + iy) * side + ix`:
/// a *block* is one (speed, heading, roll) and holds a `side x side` *plane*
/// of positions, `iy`-major so the reflection's kept half is a prefix.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GridSpec {
    /// Position step, m; index `i` lies at `(i - half) * position_step`.
    pub position_step: f64,
    /// Positions per axis (odd).
    pub side: usize,
    /// Relative headings, evenly spaced from 0.
    pub headings: usize,
    /// The roll set `C`, deg.
    pub roll_deg: Vec<f64>,
    pub v_min: f64,
    pub speed_step: f64,
    pub speeds: usize,
}

impl GridSpec {
    pub fn from_config(cfg: &Config) -> Self {
        let (side, headings, speeds) = cfg.uncoordinated.grid_sizes(&cfg.target);
        GridSpec {
            position_step: cfg.uncoordinated.position_step,
            side,
            headings,
            roll_deg: cfg.uav.roll_set_deg.clone(),
            v_min: cfg.target.v_min,
            speed_step: cfg.uncoordinated.speed_step,
            speeds,
        }
    }

    /// Index of the centre position (0 m).
    pub fn half(&self) -> usize {
        (self.side - 1) / 2
    }

    pub fn rolls(&self) -> usize {
        self.roll_deg.len()
    }

    /// Positions per block.
    pub fn plane(&self) -> usize {
        self.side * self.side
    }

    pub fn n_blocks(&self) -> usize {
        self.speeds * self.headings * self.rolls()
    }

    pub fn n_states(&self) -> usize {
        self.n_blocks() * self.plane()
    }

    pub fn block(&self, iv: usize, ih: usize, ir: usize) -> usize {
        (iv * self.headings + ih) * self.rolls() + ir
    }

    /// `(speed, heading, roll)` of a block.
    pub fn block_coords(&self, b: usize) -> (usize, usize, usize) {
        let ir = b % self.rolls();
        let rest = b / self.rolls();
        (rest / self.headings, rest % self.headings, ir)
    }

    pub fn index(&self, p: GridPoint) -> usize {
        self.block(p.iv, p.ih, p.ir) * self.plane() + p.iy * self.side + p.ix
    }

    pub fn point(&self, index: usize) -> GridPoint {
        let (b, p) = (index / self.plane(), index % self.plane());
        let (iv, ih, ir) = self.block_coords(b);
        GridPoint {
            ix: p % self.side,
            iy: p / self.side,
            ih,
            ir,
            iv,
        }
    }

    /// Position of index `i` on either axis, m.
    pub fn position(&self, i: usize) -> f64 {
        (i as f64 - self.half() as f64) * self.position_step
    }

    /// Relative heading of index `ih` in [-pi, pi). Mirror pairs are exact
    /// negations (`heading(mirror_heading(h)) == reflect_angle(heading(h))`).
    pub fn heading(&self, ih: usize) -> f64 {
        let n = self.headings;
        let step = TAU / n as f64;
        if 2 * ih < n {
            ih as f64 * step
        } else if 2 * ih == n {
            -PI
        } else {
            -((n - ih) as f64 * step)
        }
    }

    pub fn speed(&self, iv: usize) -> f64 {
        self.v_min + iv as f64 * self.speed_step
    }

    /// Nearest position index, clamped to the grid.
    pub fn nearest_position(&self, x: f64) -> usize {
        let h = self.half() as f64;
        let t = round_even(x / self.position_step).max(-h).min(h);
        (t + h) as usize
    }

    /// Nearest heading index, wrapping around.
    pub fn nearest_heading(&self, psi: f64) -> usize {
        let n = self.headings as i64;
        let k = round_even(wrap_angle(psi) * (self.headings as f64 / TAU));
        (k as i64).rem_euclid(n) as usize
    }

    /// Nearest speed index, clamped.
    pub fn nearest_speed(&self, v: f64) -> usize {
        let t = round_even((v - self.v_min) / self.speed_step)
            .max(0.0)
            .min((self.speeds - 1) as f64);
        t as usize
    }

    /// The grid point nearest a UAV's relative state (per coordinate, which
    /// is the L1-nearest point of a product grid); `None` for a roll index
    /// outside the roll set.
    pub fn nearest(&self, u: &UavRel, v: f64) -> Option<usize> {
        ((u.roll as usize) < self.rolls()).then(|| {
            self.index(GridPoint {
                ix: self.nearest_position(u.x),
                iy: self.nearest_position(u.y),
                ih: self.nearest_heading(u.psi),
                ir: u.roll as usize,
                iv: self.nearest_speed(v),
            })
        })
    }

    pub fn mirror_heading(&self, ih: usize) -> usize {
        (self.headings - ih) % self.headings
    }

    pub fn mirror_roll(&self, ir: usize) -> usize {
        self.rolls() - 1 - ir
    }

    pub fn mirror_block(&self, b: usize) -> usize {
        let (iv, ih, ir) = self.block_coords(b);
        self.block(iv, self.mirror_heading(ih), self.mirror_roll(ir))
    }

    /// Reflection of a position within a plane (`iy` flips).
    pub fn mirror_position(&self, p: usize) -> usize {
        (self.side - 1 - p / self.side) * self.side + p % self.side
    }

    /// Every state `Reduce` does not compute, with the computed state it
    /// mirrors: `f(copy, source)`, in index order of the copies (blocks
    /// whose mirror comes first, and the upper half of self-mirror blocks).
    pub fn for_each_mirror_copy(&self, mut f: impl FnMut(usize, usize)) {
        let (plane, split) = (self.plane(), (self.half() + 1) * self.side);
        for b in 0..self.n_blocks() {
            let m = self.mirror_block(b);
            let first = match m.cmp(&b) {
                std::cmp::Ordering::Less => 0,
                std::cmp::Ordering::Equal => split,
                std::cmp::Ordering::Greater => continue,
            };
            for p in first..plane {
                f(b * plane + p, m * plane + self.mirror_position(p));
            }
        }
    }

    /// Reflection of a state index.
    pub fn mirror(&self, index: usize) -> usize {
        let (b, p) = (index / self.plane(), index % self.plane());
        self.mirror_block(b) * self.plane() + self.mirror_position(p)
    }
}

/// One grid state by its coordinate indices.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct GridPoint {
    pub ix: usize,
    pub iy: usize,
    pub ih: usize,
    pub ir: usize,
    pub iv: usize,
}
