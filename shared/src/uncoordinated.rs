//! The uncoordinated baseline (SPEC 7): each UAV minimises its own
//! `trace(P_j)` by grid Monte Carlo value iteration on the single-UAV
//! target-centric state `(x, y, psir, r, v)` and flies its own
//! time-stationary `pi_0`, ignoring the other UAV.
//!
//! Recursion: `V_K(z) = g(z)`, `V_k(z) = g(z) + min_{u ∈ U(r)} (1/N_s) Σ_s
//! V_{k+1}(nearest(z'_s))` with `g = trace(P_j)` at the UAV's altitude and
//! `z'_s` the sampled successors, so `V_k` sums the `K - k + 1` stage costs of
//! SPEC 5. `pi_k` is the argmin (lowest roll index on ties).
//!
//! Speed. Given the grid heading, roll, action and target speed of a state,
//! a sampled successor (UAV trajectory and airspeed, target acceleration and
//! turn) moves the relative position by an affine map: rotate by the target's
//! turn and add an offset, while the new heading, speed and roll do not
//! depend on the position at all. So the `N_s` samples of a *combination*
//! (heading, roll, action, speed) are drawn once and serve every position of
//! the plane; a lookup is then two multiply-adds, a clamp and a round per
//! coordinate and a gather from the one plane of `V_{k+1}` the sample lands
//! in (33 KB at the paper's 91 x 91, so it stays in cache).
//!
//! Draws are fresh per step `k` (keyed by it): one shared sample set would
//! bias every step the same way, and drawing costs < 1% of a chunk.
//!
//! Reflection about the target's x-axis (`y -> -y`, `psir -> -psir`, `r ->
//! -r`, `u -> -u`) maps the problem to itself. When the roll library is
//! mirror-symmetric (the synthetic one is, by construction), a mirrored
//! sample is a sample of the mirrored state's successor law, so computing
//! one state of each mirror pair and copying the other is exact: the copy is
//! what an explicit computation with the mirrored draws gives, bit for bit
//! (tested), not merely equal in law. See [`MirrorMode`].
//!
//! Tables are `f32`: values reach ~3e5 m^2 and `f32` keeps ~6e-8 relative,
//! far below the Monte Carlo error, while a paper table is 68 MB, not 135.
//! Sums and comparisons are `f64`.

use crate::codec::{self, CodecError, Schema};
use crate::config::{Config, ConfigError};
use crate::gec::Gec;
use crate::provenance::Provenance;
use crate::rng::{Purpose, Stream, StreamKey};
use crate::roll::{RollIndex, RollLibrary, RollSet};
use crate::state::{JointAction, State, UavRel};
use crate::target::{TargetControl, TargetModel};
use crate::trig::wrap_angle;
use crate::trig::{round_even, sin_cos};
use crate::uav::UavModel;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use std::collections::HashMap;
use std::f64::consts::{PI, TAU};

/// Version of the uncoordinated policy file schema; bump on any incompatible
/// change (2: the config is embedded as TOML text, like policy schema 2).
pub const UNCOORDINATED_SCHEMA: u32 = 2;
const MAGIC: &[u8; 8] = b"TANDEMU\x01";

/// Something wrong with a task, a table, a policy file or the inputs.
#[derive(Debug, thiserror::Error)]
pub enum UncoordinatedError {
    #[error(transparent)]
    Config(#[from] ConfigError),
    #[error("task {task:?}: {msg}")]
    Task { task: UncoordinatedTask, msg: String },
    #[error("value table: {0}")]
    Table(String),
    #[error(
        "mirror mode {0:?} needs a mirror-symmetric roll library (each (r, u) the negation of (-r, -u))"
    )]
    Asymmetric(MirrorMode),
    #[error("transition model: {0}")]
    Model(String),
    #[error("not a tandem uncoordinated policy file (bad magic header)")]
    Magic,
    #[error("uncoordinated policy schema {found} is not supported (this build reads schema {UNCOORDINATED_SCHEMA})")]
    Schema { found: u32 },
    #[error("uncoordinated policy file is truncated or corrupt: {0}")]
    Decode(String),
    #[error("uncoordinated policy content is invalid: {0}")]
    Invalid(String),
}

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

/// How the reflection symmetry is used.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum MirrorMode {
    /// Compute the lower block of each mirror pair and the `y <= 0` half of
    /// each self-mirror block (heading 0 or 180 deg with roll 0); copy the
    /// rest mirrored. Needs a mirror-symmetric library. About half the work.
    Reduce,
    /// Compute every state; a mirror state averages the mirrored samples of
    /// its partner. Same bits as `Reduce` (what the tests check): the
    /// reduction changes no result.
    Explicit,
    /// Compute every state with its own draws (any library).
    Independent,
}

/// One unit of work: a contiguous range of the computed states (in state
/// index order, skipping the copied mirror states under `Reduce`) of step
/// `k` at altitude index `altitude`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
pub struct UncoordinatedTask {
    pub altitude: usize,
    pub k: usize,
    pub chunk: u32,
}

/// The values and argmin actions (roll indices) of a task's states.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ChunkResult {
    pub task: UncoordinatedTask,
    pub values: Vec<f32>,
    pub actions: Vec<u8>,
}

/// `V_k` over the whole grid for one altitude, with `pi_k` (empty for `k = K`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ValueTable {
    pub altitude: usize,
    pub k: usize,
    pub values: Vec<f32>,
    pub actions: Vec<u8>,
}

/// The random part of one sampled successor, in the kernel's draw order:
/// UAV trajectory, airspeed, target acceleration, turn rate.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Draw {
    pub trajectory: usize,
    pub airspeed: f64,
    pub accel: f64,
    pub turn: f64,
}

/// One sampled successor of a combination in grid units: the successor of
/// position `(x, y)` (grid units) is `(ct x + st y + ox, -st x + ct y + oy)`,
/// at grid heading `heading` and grid speed `speed`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GridSample {
    pub ct: f32,
    pub st: f32,
    pub ox: f32,
    pub oy: f32,
    pub heading: u32,
    pub speed: u32,
}

impl GridSample {
    /// The sample of the mirrored combination: headings negate, the turn
    /// flips, the lateral offset flips. Negation is exact, so the mirrored
    /// successor of a mirrored position is the mirror of the successor, bit
    /// for bit (see [`grid_offset`]).
    pub fn mirrored(&self, grid: &GridSpec) -> Self {
        GridSample {
            ct: self.ct,
            st: -self.st,
            ox: self.ox,
            oy: -self.oy,
            heading: grid.mirror_heading(self.heading as usize) as u32,
            speed: self.speed,
        }
    }
}

/// The computed positions of one block and where they start in the
/// sequence of computed states.
#[derive(Debug, Clone, Copy)]
struct WorkBlock {
    block: u32,
    /// A prefix of the block's plane.
    positions: u32,
    start: u64,
}

/// Everything the tasks need, derived from (config, roll library): built
/// once per job or worker and shared read-only.
pub struct UncoordinatedContext {
    pub config: Config,
    pub roll_library_hash: String,
    pub grid: GridSpec,
    pub horizon: usize,
    pub samples: usize,
    pub mode: MirrorMode,
    rolls: RollSet,
    uav: UavModel,
    target: TargetModel,
    /// Per library pair slot, the mirror permutation of its trajectories
    /// (`Some` exactly when the library is mirror-symmetric).
    mirror_perm: Option<Vec<Vec<u32>>>,
    work: Vec<WorkBlock>,
    computed: u64,
    chunk_states: u64,
    /// Grid-unit coordinates of each plane position.
    gx: Vec<f32>,
    gy: Vec<f32>,
    /// `trace(P_j)` at each plane position, per altitude index.
    cost: [Vec<f64>; 2],
}

/// `1.5 * 2^23`: adding it to an `f32` of magnitude below `2^22` rounds to
/// an integer (ties to even), which the bits then hold.
const MAGIC32: f32 = 12_582_912.0;

#[inline(always)]
fn round_bits(f: f32) -> i32 {
    ((f + MAGIC32).to_bits() as i32).wrapping_sub(MAGIC32.to_bits() as i32)
}

/// `f` clamped to `[-h, h]` (compare-and-select: one max and one min).
#[inline(always)]
fn clamp(f: f32, h: f32) -> f32 {
    let f = if f < -h { -h } else { f };
    if f > h {
        h
    } else {
        f
    }
}

/// Plane offset of the successor of grid-unit position `(x, y)`. Written so
/// the mirror is exact: mirroring negates `y`, `st` and `oy`, and IEEE
/// products and sums are sign-symmetric, so `fx` keeps its bits and `fy`
/// negates; rounding ties to even and the clamp are symmetric too.
/// Samples are finite (checked when drawn), so the clamp yields
/// `[-half, half]` and the offset is below `side^2`.
#[inline(always)]
fn grid_offset(s: &GridSample, x: f32, y: f32, half: i32, side: i32) -> usize {
    let h = half as f32;
    let fx = (s.st * y + s.ox) + s.ct * x;
    let fy = (s.oy + s.ct * y) - s.st * x;
    let rx = round_bits(clamp(fx, h)).wrapping_add(half);
    let ry = round_bits(clamp(fy, h)).wrapping_add(half);
    ry.wrapping_mul(side).wrapping_add(rx) as u32 as usize
}

/// `acc[i] += plane[successor of (gx[i], gy[i])]` for one sample.
#[inline(always)]
fn accumulate(plane: &[f32], s: &GridSample, gx: &[f32], gy: &[f32], acc: &mut [f64], half: usize) {
    let (hi, si) = (half as i32, (2 * half + 1) as i32);
    // `min(last)` changes nothing for a finite sample; it lets the compiler
    // drop the bounds check (and so vectorise the gather) without `unsafe`.
    let Some(last) = plane.len().checked_sub(1) else {
        return;
    };
    for ((a, &x), &y) in acc.iter_mut().zip(gx).zip(gy) {
        let o = grid_offset(s, x, y, hi, si);
        *a += f64::from(plane[o.min(last)]);
    }
}

/// Positions per tile of [`accumulate_all`]: a tile's accumulators and
/// coordinates (8 KB) stay in L1 while every sample passes over them, and
/// its successors fall in a few rows of each plane. Per position the
/// samples still add in order, so the tile size does not change any bit.
const TILE: usize = 512;

/// [`accumulate`] for every sample of a combination; sample `i` lands in
/// the plane starting at `v_next[planes[i]]`.
#[inline(always)]
fn accumulate_all(
    v_next: &[f32],
    planes: &[usize],
    samples: &[GridSample],
    gx: &[f32],
    gy: &[f32],
    acc: &mut [f64],
    half: usize,
) {
    let side = 2 * half + 1;
    let n = acc.len().min(gx.len()).min(gy.len());
    for t0 in (0..n).step_by(TILE) {
        let t1 = (t0 + TILE).min(n);
        for (s, &off) in samples.iter().zip(planes) {
            accumulate(
                &v_next[off..off + side * side],
                s,
                &gx[t0..t1],
                &gy[t0..t1],
                &mut acc[t0..t1],
                half,
            );
        }
    }
}

/// [`accumulate`] with explicit AVX2: eight positions at a time and one
/// `vgatherdps` (the compiler does not vectorise the gather on its own).
/// Each lane does the scalar path's operations in the same order, so the
/// bits are the same (tested).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn accumulate_avx2(
    plane: &[f32],
    s: &GridSample,
    gx: &[f32],
    gy: &[f32],
    acc: &mut [f64],
    half: usize,
) {
    use std::arch::x86_64::*;
    let side = 2 * half + 1;
    let n = acc.len().min(gx.len()).min(gy.len());
    assert!(plane.len() >= side * side, "plane shorter than side^2");
    let (ct, st) = (_mm256_set1_ps(s.ct), _mm256_set1_ps(s.st));
    let (ox, oy) = (_mm256_set1_ps(s.ox), _mm256_set1_ps(s.oy));
    let (h, nh) = (_mm256_set1_ps(half as f32), _mm256_set1_ps(-(half as f32)));
    let magic = _mm256_set1_ps(MAGIC32);
    // bits(f + MAGIC) - bits(MAGIC) + half, as in `grid_offset`.
    let unbias = _mm256_set1_epi32((MAGIC32.to_bits() as i32).wrapping_sub(half as i32));
    let sidev = _mm256_set1_epi32(side as i32);
    let mut i = 0;
    while i + 8 <= n {
        // SAFETY: `i + 8 <= n` bounds the unaligned loads and stores; the
        // gather indices are `ry * side + rx` with `rx, ry` in [0, side)
        // because max/min clamp every lane (NaN included: `maxps` returns
        // its second operand) into [-half, half] before rounding, so they
        // are below `side^2 <= plane.len()` (asserted above).
        unsafe {
            let x = _mm256_loadu_ps(gx.as_ptr().add(i));
            let y = _mm256_loadu_ps(gy.as_ptr().add(i));
            let fx = _mm256_add_ps(_mm256_add_ps(_mm256_mul_ps(st, y), ox), _mm256_mul_ps(ct, x));
            let fy = _mm256_sub_ps(_mm256_add_ps(oy, _mm256_mul_ps(ct, y)), _mm256_mul_ps(st, x));
            let cx = _mm256_min_ps(_mm256_max_ps(fx, nh), h);
            let cy = _mm256_min_ps(_mm256_max_ps(fy, nh), h);
            let rx = _mm256_sub_epi32(_mm256_castps_si256(_mm256_add_ps(cx, magic)), unbias);
            let ry = _mm256_sub_epi32(_mm256_castps_si256(_mm256_add_ps(cy, magic)), unbias);
            let idx = _mm256_add_epi32(_mm256_mullo_epi32(ry, sidev), rx);
            let v = _mm256_i32gather_ps::<4>(plane.as_ptr(), idx);
            let lo = _mm256_cvtps_pd(_mm256_castps256_ps128(v));
            let hi = _mm256_cvtps_pd(_mm256_extractf128_ps::<1>(v));
            let a = acc.as_mut_ptr().add(i);
            _mm256_storeu_pd(a, _mm256_add_pd(_mm256_loadu_pd(a), lo));
            _mm256_storeu_pd(a.add(4), _mm256_add_pd(_mm256_loadu_pd(a.add(4)), hi));
        }
        i += 8;
    }
    accumulate(plane, s, &gx[i..n], &gy[i..n], &mut acc[i..n], half);
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn accumulate_all_avx2(
    v_next: &[f32],
    planes: &[usize],
    samples: &[GridSample],
    gx: &[f32],
    gy: &[f32],
    acc: &mut [f64],
    half: usize,
) {
    let side = 2 * half + 1;
    let n = acc.len().min(gx.len()).min(gy.len());
    for t0 in (0..n).step_by(TILE) {
        let t1 = (t0 + TILE).min(n);
        for (s, &off) in samples.iter().zip(planes) {
            let plane = &v_next[off..off + side * side];
            // SAFETY: this fn has the same target features as the callee.
            unsafe { accumulate_avx2(plane, s, &gx[t0..t1], &gy[t0..t1], &mut acc[t0..t1], half) };
        }
    }
}

/// Runs the AVX2 kernel where the CPU has it. Rust never contracts `a*b+c`
/// into an FMA, the lanes repeat the scalar operations and the rest is
/// exact integer work, so both give the same bits (tested).
fn accumulate_dispatch(
    v_next: &[f32],
    planes: &[usize],
    samples: &[GridSample],
    gx: &[f32],
    gy: &[f32],
    acc: &mut [f64],
    half: usize,
) {
    dispatch_avx2!(
        accumulate_all_avx2(v_next, planes, samples, gx, gy, acc, half),
        accumulate_all(v_next, planes, samples, gx, gy, acc, half)
    )
}

/// The mirror permutation of a library: for each pair slot, `perm[j]` is the
/// trajectory of the mirror pair equal to the negation of trajectory `j`.
/// `None` when some pair has no exact mirror (then reflection is only
/// approximately a symmetry and the solver computes every state).
fn library_mirror(lib: &RollLibrary) -> Option<Vec<Vec<u32>>> {
    let rolls = &lib.rolls;
    // `+ 0.0` folds -0.0 into 0.0: negating a 0 sample gives -0.0.
    let key =
        |phi: &[f64], sign: f64| -> Vec<u64> { phi.iter().map(|p| (sign * p + 0.0).to_bits()).collect() };
    let mut perm = vec![Vec::new(); 3 * rolls.len()];
    for (r, u) in rolls.pairs() {
        let (mr, mu) = (rolls.mirror(r), rolls.mirror(u));
        let own = lib.trajectories(r, u);
        let other = lib.trajectories(mr, mu);
        if own.len() != other.len() {
            return None;
        }
        let mut by_shape: HashMap<(u64, Vec<u64>), Vec<u32>> = HashMap::new();
        for (j, t) in other.iter().enumerate().rev() {
            by_shape
                .entry((t.dt.to_bits(), key(&t.phi_deg, 1.0)))
                .or_default()
                .push(j as u32);
        }
        let mut p = Vec::with_capacity(own.len());
        for t in own {
            p.push(
                by_shape
                    .get_mut(&(t.dt.to_bits(), key(&t.phi_deg, -1.0)))?
                    .pop()?,
            );
        }
        perm[crate::roll::RollSet::pair_slot(r, u)] = p;
    }
    Some(perm)
}

impl UncoordinatedContext {
    /// The context with the reduction the library allows: `Reduce` for a
    /// mirror-symmetric library, `Independent` otherwise.
    pub fn new(cfg: &Config, lib: &RollLibrary) -> Result<Self, UncoordinatedError> {
        let mode = if library_mirror(lib).is_some() {
            MirrorMode::Reduce
        } else {
            MirrorMode::Independent
        };
        Self::with_mode(cfg, lib, mode)
    }

    pub fn with_mode(cfg: &Config, lib: &RollLibrary, mode: MirrorMode) -> Result<Self, UncoordinatedError> {
        cfg.validate()?;
        let mirror_perm = library_mirror(lib);
        if mode != MirrorMode::Independent && mirror_perm.is_none() {
            return Err(UncoordinatedError::Asymmetric(mode));
        }
        if lib.rolls.degrees() != cfg.uav.roll_set_deg.as_slice() || lib.ts != cfg.timing.ts {
            return Err(UncoordinatedError::Model(
                "the roll library's roll set or Ts differs from the config's".into(),
            ));
        }
        let grid = GridSpec::from_config(cfg);
        let (side, half) = (grid.side, grid.half());
        let plane = grid.plane();
        let mut work = Vec::new();
        let mut computed = 0u64;
        for b in 0..grid.n_blocks() {
            let m = grid.mirror_block(b);
            let positions = match mode {
                MirrorMode::Reduce if m < b => 0,
                MirrorMode::Reduce if m == b => (half + 1) * side,
                _ => plane,
            };
            if positions > 0 {
                work.push(WorkBlock {
                    block: b as u32,
                    positions: positions as u32,
                    start: computed,
                });
                computed += positions as u64;
            }
        }
        let gx: Vec<f32> = (0..plane).map(|p| (p % side) as f32 - half as f32).collect();
        let gy: Vec<f32> = (0..plane).map(|p| (p / side) as f32 - half as f32).collect();
        let gec = Gec::new(cfg);
        let cost = [0usize, 1].map(|j| {
            (0..plane)
                .map(|p| gec.individual_trace(j, grid.position(p % side), grid.position(p / side)))
                .collect()
        });
        Ok(UncoordinatedContext {
            // Path-free: the policy's config and digest name the library by content.
            config: cfg.with_library_content(&lib.content_hash()),
            roll_library_hash: lib.content_hash(),
            horizon: cfg.uncoordinated_horizon(),
            samples: cfg.uncoordinated.samples,
            mode,
            rolls: RollSet::from_config(cfg),
            uav: UavModel::new(cfg, lib),
            target: TargetModel::new(cfg),
            mirror_perm,
            work,
            computed,
            chunk_states: cfg.uncoordinated.chunk_states as u64,
            gx,
            gy,
            cost,
            grid,
        })
    }

    /// States computed per step (the rest are mirror copies).
    pub fn computed_states(&self) -> u64 {
        self.computed
    }

    pub fn n_chunks(&self) -> u32 {
        self.computed.div_ceil(self.chunk_states) as u32
    }

    /// Every task of step `k` at altitude index `altitude`.
    pub fn tasks(&self, altitude: usize, k: usize) -> Vec<UncoordinatedTask> {
        (0..self.n_chunks())
            .map(|chunk| UncoordinatedTask { altitude, k, chunk })
            .collect()
    }

    /// The chunk's range in the sequence of computed states.
    fn chunk_range(&self, chunk: u32) -> (u64, u64) {
        let lo = chunk as u64 * self.chunk_states;
        (lo, (lo + self.chunk_states).min(self.computed))
    }

    /// The (block, position range) pieces of a range of computed states.
    fn pieces(&self, lo: u64, hi: u64) -> Vec<(usize, usize, usize)> {
        let first = self.work.partition_point(|w| w.start + w.positions as u64 <= lo);
        let mut out = Vec::new();
        for w in &self.work[first..] {
            if w.start >= hi {
                break;
            }
            let p0 = lo.saturating_sub(w.start) as usize;
            let p1 = ((hi - w.start) as usize).min(w.positions as usize);
            out.push((w.block as usize, p0, p1));
        }
        out
    }

    /// (state, action, sample) lookups of a task: its cost unit.
    pub fn lookups(&self, chunk: u32) -> u64 {
        let (lo, hi) = self.chunk_range(chunk);
        self.pieces(lo, hi)
            .iter()
            .map(|&(b, p0, p1)| {
                let ir = self.grid.block_coords(b).2 as RollIndex;
                (p1 - p0) as u64 * self.rolls.allowed(ir).count() as u64 * self.samples as u64
            })
            .sum()
    }

    /// Lookups of one step at one altitude.
    pub fn lookups_per_step(&self) -> u64 {
        (0..self.n_chunks()).map(|c| self.lookups(c)).sum()
    }

    /// `V_K = g` at altitude index `altitude`.
    pub fn terminal(&self, altitude: usize) -> Result<ValueTable, UncoordinatedError> {
        let cost = self
            .cost
            .get(altitude)
            .ok_or_else(|| UncoordinatedError::Table(format!("altitude index {altitude} (there are 2)")))?;
        let plane: Vec<f32> = cost.iter().map(|&c| c as f32).collect();
        let mut values = Vec::with_capacity(self.grid.n_states());
        for _ in 0..self.grid.n_blocks() {
            values.extend_from_slice(&plane);
        }
        Ok(ValueTable {
            altitude,
            k: self.horizon,
            values,
            actions: Vec::new(),
        })
    }

    /// Draws one successor's randomness for roll `ir`, action `iu` at speed `v`.
    pub fn draw(&self, ir: RollIndex, iu: RollIndex, v: f64, rng: &mut Stream) -> Draw {
        let n = self.uav.tables(ir, iu).len();
        let trajectory = rng.below(n);
        let (lo, hi) = self.uav.airspeed_support();
        let airspeed = rng.triangle(lo, hi);
        let c = self.target.sample_control(v, rng);
        Draw {
            trajectory,
            airspeed,
            accel: c.a,
            turn: c.w,
        }
    }

    /// The grid-unit sample of a draw for the combination (heading, roll,
    /// action, speed): the single-UAV analogue of
    /// [`crate::kernel::TransitionKernel::step_one`] with the position left free.
    pub fn sample_from_draw(
        &self,
        ih: usize,
        ir: usize,
        iu: usize,
        iv: usize,
        d: &Draw,
    ) -> Result<GridSample, UncoordinatedError> {
        let psi = self.grid.heading(ih);
        let v = self.grid.speed(iv);
        let tabs = self.uav.tables(ir as RollIndex, iu as RollIndex);
        let tab = tabs.get(d.trajectory).ok_or_else(|| {
            UncoordinatedError::Model(format!("trajectory {} of {}", d.trajectory, tabs.len()))
        })?;
        let b = self.uav.body_step(tab, d.airspeed);
        let t = self.target.advance(
            v,
            TargetControl {
                a: d.accel,
                w: d.turn,
            },
        );
        // UAV displacement in the old target frame minus the target's, then
        // rotated into the new target frame.
        let (s1, c1) = sin_cos(psi);
        let px = c1 * b.dx - s1 * b.dy - t.dx;
        let py = s1 * b.dx + c1 * b.dy - t.dy;
        let (st, ct) = (t.sin, t.cos);
        let inv = 1.0 / self.grid.position_step;
        let ox = (ct * px + st * py) * inv;
        let oy = (-st * px + ct * py) * inv;
        if ![ct, st, ox, oy].iter().all(|x| x.is_finite()) {
            return Err(UncoordinatedError::Model(format!(
                "non-finite successor from heading {ih}, roll {ir}, action {iu}, speed {iv}: {d:?}"
            )));
        }
        Ok(GridSample {
            ct: ct as f32,
            st: st as f32,
            ox: ox as f32,
            oy: oy as f32,
            heading: self.grid.nearest_heading(psi + b.dpsi - t.dpsi) as u32,
            speed: self.grid.nearest_speed(t.v) as u32,
        })
    }

    /// The `N_s` samples of a combination, from its own stream
    /// `(seed, Uncoordinated, [altitude, k, heading, roll, action, speed])`.
    pub fn combo_samples(
        &self,
        altitude: usize,
        k: usize,
        (ih, ir, iu, iv): (usize, usize, usize, usize),
        out: &mut Vec<GridSample>,
    ) -> Result<(), UncoordinatedError> {
        out.clear();
        let key = StreamKey::new(
            self.config.seed,
            Purpose::Uncoordinated,
            &[
                altitude as u64,
                k as u64,
                ih as u64,
                ir as u64,
                iu as u64,
                iv as u64,
            ],
        );
        let mut rng = key.stream(0);
        let v = self.grid.speed(iv);
        for _ in 0..self.samples {
            let d = self.draw(ir as RollIndex, iu as RollIndex, v, &mut rng);
            out.push(self.sample_from_draw(ih, ir, iu, iv, &d)?);
        }
        Ok(())
    }

    /// The draw of the mirrored combination that mirrors `d` (library
    /// trajectory by the mirror permutation, opposite turn).
    pub fn mirror_draw(&self, ir: usize, iu: usize, d: &Draw) -> Option<Draw> {
        let perm = self.mirror_perm.as_ref()?;
        let j = *perm[RollSet::pair_slot(ir as RollIndex, iu as RollIndex)].get(d.trajectory)?;
        Some(Draw {
            trajectory: j as usize,
            turn: -d.turn,
            ..*d
        })
    }

    /// Values and argmins of the positions `p0..p1` of block `b`.
    #[allow(clippy::too_many_arguments)]
    fn run_piece(
        &self,
        task: UncoordinatedTask,
        b: usize,
        (p0, p1): (usize, usize),
        v_next: &[f32],
        scratch: &mut Scratch,
        values: &mut Vec<f32>,
        actions: &mut Vec<u8>,
    ) -> Result<(), UncoordinatedError> {
        let g = &self.grid;
        let (iv, ih, ir) = g.block_coords(b);
        let plane = g.plane();
        // Where this piece's samples come from: its own combinations, or (in
        // `Explicit` mode) the mirror of its partner's.
        let split = (g.half() + 1) * g.side;
        let m = g.mirror_block(b);
        let segments: Vec<(usize, usize, bool)> = match self.mode {
            MirrorMode::Explicit if m < b => vec![(p0, p1, true)],
            MirrorMode::Explicit if m == b && p1 > split => {
                let mid = p0.max(split);
                [(p0, mid, false), (mid, p1, true)]
                    .into_iter()
                    .filter(|s| s.0 < s.1)
                    .collect()
            }
            _ => vec![(p0, p1, false)],
        };
        let n = p1 - p0;
        scratch.best.clear();
        scratch.best.resize(n, f64::INFINITY);
        scratch.best_u.clear();
        scratch.best_u.resize(n, u8::MAX);
        let inv_n = 1.0 / self.samples as f64;
        let cost = &self.cost[task.altitude];
        let allowed: Vec<RollIndex> = self.rolls.allowed(ir as RollIndex).collect();
        for &(s0, s1, mirrored) in &segments {
            // Ties go to the lowest roll index; a mirror state's to the
            // highest, the mirror of its partner's choice, so `Explicit`
            // decides exactly like `Reduce` (which copies mirrored actions).
            let order: Vec<RollIndex> = if mirrored {
                allowed.iter().rev().copied().collect()
            } else {
                allowed.clone()
            };
            for u in order {
                let iu = u as usize;
                if mirrored {
                    let (sv, sh, sr) = g.block_coords(m);
                    self.combo_samples(
                        task.altitude,
                        task.k,
                        (sh, sr, g.mirror_roll(iu), sv),
                        &mut scratch.samples,
                    )?;
                    for s in scratch.samples.iter_mut() {
                        *s = s.mirrored(g);
                    }
                } else {
                    self.combo_samples(task.altitude, task.k, (ih, ir, iu, iv), &mut scratch.samples)?;
                }
                scratch.planes.clear();
                scratch.planes.extend(
                    scratch
                        .samples
                        .iter()
                        .map(|s| g.block(s.speed as usize, s.heading as usize, iu) * plane),
                );
                let acc = &mut scratch.acc;
                acc.clear();
                acc.resize(s1 - s0, 0.0);
                accumulate_dispatch(
                    v_next,
                    &scratch.planes,
                    &scratch.samples,
                    &self.gx[s0..s1],
                    &self.gy[s0..s1],
                    acc,
                    g.half(),
                );
                for (i, a) in acc.iter().enumerate() {
                    let q = cost[s0 + i] + a * inv_n;
                    let j = s0 - p0 + i;
                    if q < scratch.best[j] {
                        scratch.best[j] = q;
                        scratch.best_u[j] = u;
                    }
                }
            }
        }
        values.extend(scratch.best.iter().map(|&q| q as f32));
        actions.extend_from_slice(&scratch.best_u);
        Ok(())
    }

    fn check_task(&self, task: UncoordinatedTask) -> Result<(), UncoordinatedError> {
        let bad = |msg: String| Err(UncoordinatedError::Task { task, msg });
        if task.altitude >= 2 {
            return bad("altitude index must be 0 or 1".into());
        }
        if task.k >= self.horizon {
            return bad(format!("step k must be below the horizon {}", self.horizon));
        }
        if task.chunk >= self.n_chunks() {
            return bad(format!("chunk must be below {}", self.n_chunks()));
        }
        Ok(())
    }
}

#[derive(Default)]
struct Scratch {
    samples: Vec<GridSample>,
    planes: Vec<usize>,
    acc: Vec<f64>,
    best: Vec<f64>,
    best_u: Vec<u8>,
}

/// One task: the values and argmins of its states given `V_{k+1}`. Its bits
/// depend only on (config, roll library, task): every draw is keyed by the
/// combination it belongs to, never by chunk size, thread or worker.
pub fn run_chunk(
    ctx: &UncoordinatedContext,
    task: UncoordinatedTask,
    v_next: &ValueTable,
) -> Result<ChunkResult, UncoordinatedError> {
    ctx.check_task(task)?;
    if v_next.altitude != task.altitude || v_next.k != task.k + 1 {
        return Err(UncoordinatedError::Task {
            task,
            msg: format!(
                "needs V_{} at altitude index {}, got V_{} at altitude index {}",
                task.k + 1,
                task.altitude,
                v_next.k,
                v_next.altitude
            ),
        });
    }
    if v_next.values.len() != ctx.grid.n_states() {
        return Err(UncoordinatedError::Task {
            task,
            msg: format!(
                "V_{} has {} values, the grid {} states",
                v_next.k,
                v_next.values.len(),
                ctx.grid.n_states()
            ),
        });
    }
    let (lo, hi) = ctx.chunk_range(task.chunk);
    let mut values = Vec::with_capacity((hi - lo) as usize);
    let mut actions = Vec::with_capacity((hi - lo) as usize);
    let mut scratch = Scratch::default();
    for (b, p0, p1) in ctx.pieces(lo, hi) {
        ctx.run_piece(
            task,
            b,
            (p0, p1),
            &v_next.values,
            &mut scratch,
            &mut values,
            &mut actions,
        )?;
    }
    Ok(ChunkResult {
        task,
        values,
        actions,
    })
}

/// The chunks of step `k` (all of them, any order) as `V_k` and `pi_k`,
/// with the mirror states filled in under `Reduce`.
pub fn assemble(
    ctx: &UncoordinatedContext,
    altitude: usize,
    k: usize,
    chunks: Vec<ChunkResult>,
) -> Result<ValueTable, UncoordinatedError> {
    let g = &ctx.grid;
    let n = g.n_states();
    let mut values = vec![f32::NAN; n];
    let mut actions = vec![u8::MAX; n];
    let mut seen = vec![false; ctx.n_chunks() as usize];
    for c in chunks {
        let t = c.task;
        if t.altitude != altitude || t.k != k {
            return Err(UncoordinatedError::Task {
                task: t,
                msg: format!("does not belong to step {k} at altitude index {altitude}"),
            });
        }
        ctx.check_task(t)?;
        if std::mem::replace(&mut seen[t.chunk as usize], true) {
            return Err(UncoordinatedError::Task {
                task: t,
                msg: "delivered twice".into(),
            });
        }
        let (lo, hi) = ctx.chunk_range(t.chunk);
        if c.values.len() as u64 != hi - lo || c.actions.len() as u64 != hi - lo {
            return Err(UncoordinatedError::Task {
                task: t,
                msg: format!(
                    "{} values and {} actions for {} states",
                    c.values.len(),
                    c.actions.len(),
                    hi - lo
                ),
            });
        }
        let mut off = 0;
        for (b, p0, p1) in ctx.pieces(lo, hi) {
            let base = b * g.plane();
            values[base + p0..base + p1].copy_from_slice(&c.values[off..off + p1 - p0]);
            actions[base + p0..base + p1].copy_from_slice(&c.actions[off..off + p1 - p0]);
            off += p1 - p0;
        }
    }
    if let Some(missing) = seen.iter().position(|s| !s) {
        return Err(UncoordinatedError::Table(format!(
            "step {k} at altitude index {altitude}: chunk {missing} is missing"
        )));
    }
    if ctx.mode == MirrorMode::Reduce {
        let plane = g.plane();
        let split = (g.half() + 1) * g.side;
        for b in 0..g.n_blocks() {
            let m = g.mirror_block(b);
            let first = match m.cmp(&b) {
                std::cmp::Ordering::Less => 0,
                std::cmp::Ordering::Equal => split,
                std::cmp::Ordering::Greater => continue,
            };
            for p in first..plane {
                let src = m * plane + g.mirror_position(p);
                values[b * plane + p] = values[src];
                actions[b * plane + p] = g.mirror_roll(actions[src] as usize) as u8;
            }
        }
    }
    Ok(ValueTable {
        altitude,
        k,
        values,
        actions,
    })
}

/// `pi_0` and `V_0` of one altitude.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AltitudePolicy {
    /// Altitude above the target, m.
    pub altitude_m: f64,
    /// `pi_0` per grid state (roll index of the setpoint).
    pub actions: Vec<u8>,
    /// `V_0` per grid state, m^2 (diagnostics).
    pub values: Vec<f32>,
}

/// Solves one altitude locally: `k = K-1 .. 0`, chunks in parallel on the
/// current rayon pool. `progress` receives the lookups of each finished task.
pub fn solve_altitude(
    ctx: &UncoordinatedContext,
    altitude: usize,
    progress: &(dyn Fn(u64) + Sync),
) -> Result<AltitudePolicy, UncoordinatedError> {
    let mut v = ctx.terminal(altitude)?;
    for k in (0..ctx.horizon).rev() {
        let chunks = ctx
            .tasks(altitude, k)
            .par_iter()
            .map(|&t| {
                let r = run_chunk(ctx, t, &v)?;
                progress(ctx.lookups(t.chunk));
                Ok(r)
            })
            .collect::<Result<Vec<_>, UncoordinatedError>>()?;
        v = assemble(ctx, altitude, k, chunks)?;
    }
    Ok(AltitudePolicy {
        altitude_m: ctx.config.uav.altitudes[altitude],
        actions: v.actions,
        values: v.values,
    })
}

/// Solves both altitudes locally.
pub fn solve(
    ctx: &UncoordinatedContext,
    progress: &(dyn Fn(u64) + Sync),
) -> Result<UncoordinatedPolicy, UncoordinatedError> {
    let a = solve_altitude(ctx, 0, progress)?;
    let b = solve_altitude(ctx, 1, progress)?;
    Ok(UncoordinatedPolicy::new(ctx, [a, b]))
}

/// [`UncoordinatedPolicy`] as encoded, its config still TOML text (see
/// `policy::PolicyDataWire`: the config's error keeps its field).
#[derive(Deserialize)]
struct UncoordinatedPolicyWire {
    provenance: Provenance,
    config: String,
    grid: GridSpec,
    horizon: usize,
    altitudes: [AltitudePolicy; 2],
}

/// The uncoordinated baseline: `pi_0` (and `V_0`) per altitude on the grid.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct UncoordinatedPolicy {
    pub provenance: Provenance,
    #[serde(with = "crate::config::as_toml")]
    pub config: Config,
    pub grid: GridSpec,
    pub horizon: usize,
    /// Indexed like `config.uav.altitudes`.
    pub altitudes: [AltitudePolicy; 2],
}

impl UncoordinatedPolicy {
    pub fn new(ctx: &UncoordinatedContext, altitudes: [AltitudePolicy; 2]) -> Self {
        UncoordinatedPolicy {
            provenance: Provenance::of(&ctx.config, &ctx.roll_library_hash),
            config: ctx.config.clone(),
            grid: ctx.grid.clone(),
            horizon: ctx.horizon,
            altitudes,
        }
    }

    /// SHA-256 of the content (config, roll library, seed, tables), never
    /// the crate version.
    pub fn digest(&self) -> String {
        let mut h = Sha256::new();
        h.update(b"tandem-uncoordinated-v1\0");
        h.update(self.config.to_toml().as_bytes());
        h.update(self.provenance.roll_library_hash.as_bytes());
        h.update(self.provenance.seed.to_le_bytes());
        for a in &self.altitudes {
            h.update(a.altitude_m.to_le_bytes());
            h.update((a.actions.len() as u64).to_le_bytes());
            h.update(&a.actions);
            for v in &a.values {
                h.update(v.to_bits().to_le_bytes());
            }
        }
        hex::encode(h.finalize())
    }

    pub fn to_bytes(&self) -> Result<Vec<u8>, UncoordinatedError> {
        encode_blob(MAGIC, self)
    }

    /// Decodes and validates: config, grid and horizon consistent with it,
    /// table sizes, every action allowed from its state's roll, finite values.
    pub fn from_bytes(bytes: &[u8]) -> Result<Self, UncoordinatedError> {
        let w: UncoordinatedPolicyWire = decode_blob(MAGIC, bytes)?;
        let p = UncoordinatedPolicy {
            config: Config::from_toml_str(&w.config, "embedded config")
                .map_err(|e| UncoordinatedError::Invalid(e.to_string()))?,
            provenance: w.provenance,
            grid: w.grid,
            horizon: w.horizon,
            altitudes: w.altitudes,
        };
        p.validate()?;
        Ok(p)
    }

    fn validate(&self) -> Result<(), UncoordinatedError> {
        let bad = |m: String| Err(UncoordinatedError::Invalid(m));
        self.config
            .validate()
            .map_err(|e| UncoordinatedError::Invalid(e.to_string()))?;
        if self.grid != GridSpec::from_config(&self.config) {
            return bad("grid does not match the config's [uncoordinated] section".into());
        }
        if self.horizon != self.config.uncoordinated_horizon() {
            return bad(format!(
                "horizon {} differs from the config's {}",
                self.horizon,
                self.config.uncoordinated_horizon()
            ));
        }
        let g = &self.grid;
        let rolls = RollSet::new(&g.roll_deg);
        let n = g.n_states();
        for (j, a) in self.altitudes.iter().enumerate() {
            if a.altitude_m != self.config.uav.altitudes[j] {
                return bad(format!(
                    "altitude {j} is {} m, the config says {} m",
                    a.altitude_m, self.config.uav.altitudes[j]
                ));
            }
            if a.actions.len() != n || a.values.len() != n {
                return bad(format!(
                    "altitude {j}: {} actions and {} values for {n} grid states",
                    a.actions.len(),
                    a.values.len()
                ));
            }
            if let Some(i) = a.values.iter().position(|v| !v.is_finite()) {
                return bad(format!("altitude {j}: value of state {i} is not finite"));
            }
            let plane = g.plane();
            for (i, &u) in a.actions.iter().enumerate() {
                let ir = g.block_coords(i / plane).2 as RollIndex;
                if !rolls.is_allowed(ir, u) {
                    return bad(format!(
                        "altitude {j}: action {u} of state {i} is not allowed from roll {ir}"
                    ));
                }
            }
        }
        Ok(())
    }
}

/// Each UAV applies its own altitude's `pi_0` at the grid point nearest its
/// own part of the state (position, heading, roll, shared target speed).
pub struct UncoordinatedStrategy {
    grid: GridSpec,
    actions: [Vec<u8>; 2],
    name: String,
}

impl UncoordinatedStrategy {
    pub fn new(p: &UncoordinatedPolicy) -> Self {
        UncoordinatedStrategy {
            grid: p.grid.clone(),
            actions: [p.altitudes[0].actions.clone(), p.altitudes[1].actions.clone()],
            name: "uncoordinated".to_string(),
        }
    }

    /// The same strategy reported under `name` (several baselines in one
    /// evaluation need distinct names).
    pub fn named(mut self, name: String) -> Self {
        self.name = name;
        self
    }

    /// UAV `j`'s setpoint; holds the roll for a roll outside the grid's set.
    pub fn decide_uav(&self, j: usize, u: &UavRel, v: f64) -> RollIndex {
        self.grid
            .nearest(u, v)
            .and_then(|i| self.actions[j].get(i).copied())
            .unwrap_or(u.roll)
    }
}

impl crate::closed_loop::Strategy for UncoordinatedStrategy {
    fn name(&self) -> &str {
        &self.name
    }

    fn decide(&self, s: &State, _run: u64, _step: usize) -> JointAction {
        JointAction([
            self.decide_uav(0, &s.uav[0], s.v),
            self.decide_uav(1, &s.uav[1], s.v),
        ])
    }
}

// --- The distributed job's blobs (coordinator checkpoints, committed steps).

const MAGIC_TABLE: &[u8; 8] = b"TANDEMV\x01";
const MAGIC_CHUNKS: &[u8; 8] = b"TANDEMC\x01";
const MAGIC_STEP_TABLES: &[u8; 8] = b"TANDEMI\x01";

/// The uncoordinated formats' one schema (no checksum trailer: their blobs
/// are verified by content address in the store).
const SCHEMA: Schema = Schema {
    number: UNCOORDINATED_SCHEMA,
    checksummed: false,
};

impl From<CodecError> for UncoordinatedError {
    fn from(e: CodecError) -> Self {
        match e {
            CodecError::Magic => UncoordinatedError::Magic,
            CodecError::Schema { found } => UncoordinatedError::Schema { found },
            CodecError::Checksum => UncoordinatedError::Decode("checksum mismatch".into()),
            CodecError::Decode(m) => UncoordinatedError::Decode(m),
        }
    }
}

fn encode_blob<T: Serialize>(magic: &[u8; 8], v: &T) -> Result<Vec<u8>, UncoordinatedError> {
    Ok(codec::encode(magic, SCHEMA, v)?)
}

fn decode_blob<T: for<'de> Deserialize<'de>>(magic: &[u8; 8], bytes: &[u8]) -> Result<T, UncoordinatedError> {
    Ok(codec::decode(magic, &[SCHEMA], bytes)?)
}

/// Finished tasks of one step, as checkpointed by the coordinator.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ChunkBatch {
    pub k: usize,
    pub results: Vec<ChunkResult>,
}

impl ChunkBatch {
    pub fn to_bytes(&self) -> Result<Vec<u8>, UncoordinatedError> {
        encode_blob(MAGIC_CHUNKS, self)
    }

    /// Decodes only; every result still needs `check_result`.
    pub fn from_bytes(bytes: &[u8]) -> Result<Self, UncoordinatedError> {
        decode_blob(MAGIC_CHUNKS, bytes)
    }
}

/// A committed step `k` of an uncoordinated job: the content hashes of the
/// `V_k` / `pi_k` table blob of each altitude. Small, so the manifest names
/// it and a worker fetches only the (large) table it needs.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StepTables {
    pub k: usize,
    /// Indexed like `config.uav.altitudes`.
    pub tables: [String; 2],
}

impl StepTables {
    pub fn to_bytes(&self) -> Result<Vec<u8>, UncoordinatedError> {
        encode_blob(MAGIC_STEP_TABLES, self)
    }

    /// Decodes and checks it is step `k`'s index naming two sha256 blobs.
    pub fn from_bytes(bytes: &[u8], k: usize) -> Result<Self, UncoordinatedError> {
        let s: StepTables = decode_blob(MAGIC_STEP_TABLES, bytes)?;
        if s.k != k {
            return Err(UncoordinatedError::Table(format!(
                "step index holds step {}, expected step {k}",
                s.k
            )));
        }
        for t in &s.tables {
            if t.len() != 64 || !t.chars().all(|c| c.is_ascii_hexdigit()) {
                return Err(UncoordinatedError::Table(format!(
                    "step {k} index: `{t}` is not a sha256 blob name"
                )));
            }
        }
        Ok(s)
    }
}

impl ValueTable {
    pub fn to_bytes(&self) -> Result<Vec<u8>, UncoordinatedError> {
        encode_blob(MAGIC_TABLE, self)
    }
}

impl UncoordinatedContext {
    /// Decodes a committed `V_k` table of `altitude` and checks it against
    /// the grid (sizes, finite values, allowed actions): workers and the
    /// coordinator read these from the store.
    pub fn decode_table(
        &self,
        bytes: &[u8],
        altitude: usize,
        k: usize,
    ) -> Result<ValueTable, UncoordinatedError> {
        let t: ValueTable = decode_blob(MAGIC_TABLE, bytes)?;
        let bad = |m: String| Err(UncoordinatedError::Table(m));
        if t.altitude != altitude || t.k != k {
            return bad(format!(
                "holds V_{} at altitude index {}, expected V_{k} at altitude index {altitude}",
                t.k, t.altitude
            ));
        }
        let n = self.grid.n_states();
        if t.values.len() != n || t.actions.len() != n {
            return bad(format!(
                "V_{k}: {} values and {} actions for {n} grid states",
                t.values.len(),
                t.actions.len()
            ));
        }
        if let Some(i) = t.values.iter().position(|v| !v.is_finite()) {
            return bad(format!("V_{k}: value of state {i} is not finite"));
        }
        let plane = self.grid.plane();
        for (i, &u) in t.actions.iter().enumerate() {
            let ir = self.grid.block_coords(i / plane).2 as RollIndex;
            if !self.rolls.is_allowed(ir, u) {
                return bad(format!(
                    "pi_{k}: action {u} of state {i} is not allowed from roll {ir}"
                ));
            }
        }
        Ok(t)
    }

    /// States of a chunk (its result holds this many values and actions).
    pub fn chunk_len(&self, chunk: u32) -> usize {
        let (lo, hi) = self.chunk_range(chunk);
        hi.saturating_sub(lo) as usize
    }

    /// Largest chunk result in bytes (values f32 + actions u8 per state):
    /// what bounds the size of a submission.
    pub fn max_chunk_bytes(&self) -> usize {
        self.chunk_states.min(self.computed) as usize * 5
    }

    /// Whether a result (from a worker or a checkpoint) is acceptable for
    /// step `k`: a task of the step, one value and one action per state of
    /// the chunk, finite values, every action allowed from its state's roll.
    pub fn check_result(&self, r: &ChunkResult, k: usize) -> Result<(), UncoordinatedError> {
        let task = r.task;
        let bad = |msg: String| Err(UncoordinatedError::Task { task, msg });
        if task.k != k {
            return bad(format!("is not a task of step {k}"));
        }
        self.check_task(task)?;
        let n = self.chunk_len(task.chunk);
        if r.values.len() != n || r.actions.len() != n {
            return bad(format!(
                "{} values and {} actions for {n} states",
                r.values.len(),
                r.actions.len()
            ));
        }
        if let Some(i) = r.values.iter().position(|v| !v.is_finite()) {
            return bad(format!("value {i} is not finite"));
        }
        let (lo, hi) = self.chunk_range(task.chunk);
        let mut off = 0;
        for (b, p0, p1) in self.pieces(lo, hi) {
            let ir = self.grid.block_coords(b).2 as RollIndex;
            for (i, &u) in r.actions[off..off + p1 - p0].iter().enumerate() {
                if !self.rolls.is_allowed(ir, u) {
                    return bad(format!(
                        "action {u} of state {} is not allowed from roll {ir}",
                        off + i
                    ));
                }
            }
            off += p1 - p0;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::closed_loop::{initial_condition, simulate_runs, RandomStrategy, Strategy};
    use crate::config::UncoordinatedConfig;
    use crate::kernel::TransitionKernel;
    use crate::target::TargetState;

    /// A small grid on the quick models: 13 x 13 positions every 10 m, 8
    /// headings, 3 speeds, 5 rolls (20,280 states), K = 3.
    fn small_cfg() -> Config {
        let mut c = Config::preset("quick").unwrap();
        c.roll_library.trajectories = 6;
        c.uncoordinated = UncoordinatedConfig {
            position_max: 60.0,
            position_step: 10.0,
            heading_step_deg: 45.0,
            speed_step: 4.0,
            samples: 16,
            horizon: Some(3),
            chunk_states: 1000,
        };
        c
    }

    /// `small_cfg` with (numerically) deterministic dynamics: identical
    /// noise-free roll responses, fixed airspeed, target acceleration and
    /// turn bounded by 1e-9 m/s^2 and 1e-12 rad/s (the config needs them
    /// positive; the speed and position they move are far below a grid step).
    fn deterministic_cfg() -> Config {
        let mut c = small_cfg();
        c.roll_library.trajectories = 2;
        c.roll_library.wn = [4.5, 4.5];
        c.roll_library.zeta = [0.8, 0.8];
        c.roll_library.gust_std_deg = 0.0;
        c.uav.airspeed_std = 0.0;
        c.target.accel_max = 1e-9;
        c.target.turn_rate_max = 1e-12;
        c.uncoordinated.samples = 4;
        c
    }

    fn context(cfg: &Config, mode: MirrorMode) -> UncoordinatedContext {
        let lib = RollLibrary::synthesize(cfg).unwrap();
        UncoordinatedContext::with_mode(cfg, &lib, mode).unwrap()
    }

    fn bits(v: &[f32]) -> Vec<u32> {
        v.iter().map(|x| x.to_bits()).collect()
    }

    /// Plane offset of the grid successor of plane position `p` under `s`.
    fn offset(ctx: &UncoordinatedContext, s: &GridSample, p: usize) -> usize {
        let g = &ctx.grid;
        grid_offset(s, ctx.gx[p], ctx.gy[p], g.half() as i32, g.side as i32)
    }

    #[test]
    fn presets_define_the_spec_grid() {
        let c = Config::preset("paper").unwrap();
        let g = GridSpec::from_config(&c);
        assert_eq!((g.side, g.headings, g.rolls(), g.speeds), (91, 24, 5, 17));
        assert_eq!(g.n_states(), 16_893_240);
        assert_eq!(c.uncoordinated.samples, 1000);
        assert_eq!(c.uncoordinated_horizon(), 15);
        assert_eq!(c.uncoordinated, UncoordinatedConfig::default());
        let q = Config::preset("quick").unwrap();
        assert_eq!(q.uncoordinated_horizon(), q.timing.horizon);
        // A config written before the section existed loads with the paper grid.
        let text = c.to_toml();
        let cut = &text[..text.find("[uncoordinated]").unwrap()];
        assert_eq!(Config::from_toml_str(cut, "old").unwrap(), c);
    }

    #[test]
    fn bad_config_values_are_rejected_naming_the_field() {
        fn expect(f: impl Fn(&mut UncoordinatedConfig), field: &str) {
            let mut c = Config::preset("paper").unwrap();
            f(&mut c.uncoordinated);
            match c.validate() {
                Err(ConfigError::Invalid { field: got, .. }) => assert_eq!(got, field),
                other => panic!("expected an error on {field}, got {other:?}"),
            }
        }
        expect(|u| u.position_max = 0.0, "uncoordinated.position_max");
        expect(|u| u.position_max = f64::NAN, "uncoordinated.position_max");
        expect(|u| u.position_step = -5.0, "uncoordinated.position_step");
        expect(|u| u.position_step = 7.0, "uncoordinated.position_step"); // 225 / 7
        expect(|u| u.position_step = 0.05, "uncoordinated.position_step"); // 9001 per axis
        expect(|u| u.heading_step_deg = 0.0, "uncoordinated.heading_step_deg");
        expect(|u| u.heading_step_deg = 25.0, "uncoordinated.heading_step_deg");
        expect(|u| u.heading_step_deg = 720.0, "uncoordinated.heading_step_deg");
        expect(|u| u.speed_step = 0.3, "uncoordinated.speed_step"); // 8 / 0.3
        expect(|u| u.speed_step = f64::INFINITY, "uncoordinated.speed_step");
        expect(|u| u.samples = 0, "uncoordinated.samples");
        expect(|u| u.horizon = Some(0), "uncoordinated.horizon");
        expect(|u| u.chunk_states = 0, "uncoordinated.chunk_states");
        // Fine everywhere: too many states in all.
        expect(
            |u| {
                u.position_step = 0.25;
                u.heading_step_deg = 1.0;
                u.speed_step = 0.1;
            },
            "uncoordinated.position_step",
        );
        let mut c = Config::preset("paper").unwrap();
        c.uncoordinated.horizon = Some(4);
        assert!(c.validate().is_ok());
        assert_eq!(c.uncoordinated_horizon(), 4);
        // And from TOML, the dotted name reaches the user.
        let text = Config::preset("paper")
            .unwrap()
            .to_toml()
            .replace("heading_step_deg = 15.0", "heading_step_deg = 7.0");
        let e = Config::from_toml_str(&text, "x.toml").unwrap_err().to_string();
        assert!(e.contains("uncoordinated.heading_step_deg"), "{e}");
    }

    #[test]
    fn grid_indexing_and_mirror_maps() {
        let ctx = context(&small_cfg(), MirrorMode::Reduce);
        let g = &ctx.grid;
        for i in (0..g.n_states()).step_by(7) {
            let p = g.point(i);
            assert_eq!(g.index(p), i);
            let m = g.mirror(i);
            assert_eq!(g.mirror(m), i);
            let (pm, u) = (
                g.point(m),
                UavRel {
                    x: g.position(p.ix),
                    y: g.position(p.iy),
                    psi: g.heading(p.ih),
                    roll: p.ir as u8,
                },
            );
            assert_eq!(g.nearest(&u, g.speed(p.iv)), Some(i));
            assert_eq!((pm.ix, pm.iv), (p.ix, p.iv));
            assert_eq!(g.position(pm.iy), -g.position(p.iy));
            // `==`: heading 0 reflects to -0.0.
            assert!(g.heading(pm.ih) == crate::state::reflect_angle(g.heading(p.ih)));
            assert_eq!(pm.ir, g.mirror_roll(p.ir));
        }
        // Off-grid points snap to the nearest node, clamped and wrapped.
        let u = UavRel {
            x: 1e4,
            y: -14.0,
            psi: 3.0,
            roll: 2,
        };
        let p = g.point(g.nearest(&u, 100.0).unwrap());
        assert_eq!((p.ix, p.iy, p.ih, p.iv), (12, 5, 4, 2));
        let p = g.point(g.nearest(&UavRel { psi: -0.3, ..u }, 6.4).unwrap());
        assert_eq!((p.ih, p.iv), (0, 0));
        assert_eq!(g.nearest(&UavRel { roll: 5, ..u }, 8.0), None);
        // Reduce computes about half of the states.
        let frac = ctx.computed_states() as f64 / g.n_states() as f64;
        assert!((0.5..0.6).contains(&frac), "{frac}");
    }

    #[test]
    fn affine_successor_matches_world_frame_step() {
        // The precomputed sample applied to a position must give the state a
        // world-frame step of both vehicles gives (same draws, same order),
        // re-expressed in the new target frame: continuously to f32
        // precision, and on the grid except within 1e-3 grid units of a
        // rounding boundary (where f32 and f64 may round differently).
        let mut cfg = small_cfg();
        cfg.uncoordinated.position_max = 120.0; // successors mostly inside
        let ctx = context(&cfg, MirrorMode::Reduce);
        let g = &ctx.grid;
        let mut pick = Stream::new(1, Purpose::Test, &[]);
        let (mut compared, mut skipped) = (0, 0);
        for trial in 0..20_000u64 {
            let (ih, ir, iv) = (pick.below(g.headings), pick.below(5), pick.below(g.speeds));
            let iu = ctx.rolls.allowed(ir as u8).nth(pick.below(3)).unwrap_or(ir as u8) as usize;
            let p = pick.below(g.plane());
            let key = StreamKey::new(2, Purpose::Test, &[trial]);
            let d = ctx.draw(ir as u8, iu as u8, g.speed(iv), &mut key.stream(0));
            let s = ctx.sample_from_draw(ih, ir, iu, iv, &d).unwrap();

            let mut rng = key.stream(0);
            let t0 = TargetState {
                x: 0.0,
                y: 0.0,
                psi: 0.0,
                v: g.speed(iv),
            };
            let rel0 = UavRel {
                x: g.position(p % g.side),
                y: g.position(p / g.side),
                psi: g.heading(ih),
                roll: ir as u8,
            };
            let pose = ctx.uav.step(rel0.to_world(&t0), iu as u8, &mut rng);
            let t1 = ctx.target.step(t0, &mut rng);
            let rel = UavRel::from_world(&pose, &t1);

            let (x, y) = (ctx.gx[p] as f64, ctx.gy[p] as f64);
            let fx = s.ct as f64 * x + s.st as f64 * y + s.ox as f64;
            let fy = -(s.st as f64) * x + s.ct as f64 * y + s.oy as f64;
            let (wx, wy) = (rel.x / g.position_step, rel.y / g.position_step);
            assert!(
                (fx - wx).abs() < 1e-4 && (fy - wy).abs() < 1e-4,
                "{fx} {wx} {fy} {wy}"
            );

            let frac = |t: f64| (t - t.floor() - 0.5).abs();
            let hpos = rel.psi * g.headings as f64 / TAU;
            let vpos = (t1.v - g.v_min) / g.speed_step;
            if frac(wx) < 1e-3 || frac(wy) < 1e-3 || frac(hpos) < 1e-9 || frac(vpos) < 1e-9 {
                skipped += 1;
                continue;
            }
            let want = g.nearest(&rel, t1.v).unwrap();
            let got = g.block(s.speed as usize, s.heading as usize, iu) * g.plane() + offset(&ctx, &s, p);
            assert_eq!(g.point(got), g.point(want), "trial {trial}");
            compared += 1;
        }
        assert!(skipped < compared / 100, "{skipped} skipped of {compared}");
    }

    /// Enumeration of every action sequence on the grid for deterministic
    /// dynamics (test helper).
    struct BruteForce<'a> {
        ctx: &'a UncoordinatedContext,
        alt: usize,
        samples: std::cell::RefCell<Vec<GridSample>>,
    }

    impl BruteForce<'_> {
        /// The grid successor of state `i` under action `u` at step `t`: the
        /// combination's first sample (all of them agree).
        fn successor(&self, t: usize, i: usize, u: usize) -> usize {
            let (ctx, g) = (self.ctx, &self.ctx.grid);
            let pt = g.point(i);
            let mut samples = self.samples.borrow_mut();
            ctx.combo_samples(self.alt, t, (pt.ih, pt.ir, u, pt.iv), &mut samples)
                .unwrap();
            let p = i % g.plane();
            let o = offset(ctx, &samples[0], p);
            assert!(samples.iter().all(|s| offset(ctx, s, p) == o));
            g.block(samples[0].speed as usize, samples[0].heading as usize, u) * g.plane() + o
        }

        /// Minimum over all action sequences from state `i` at step `t` of
        /// the summed stage costs through step K.
        fn best(&self, t: usize, i: usize) -> f64 {
            let (ctx, g) = (self.ctx, &self.ctx.grid);
            let c = ctx.cost[self.alt][i % g.plane()];
            if t == ctx.horizon {
                return c;
            }
            let r = g.point(i).ir as u8;
            let m = ctx
                .rolls
                .allowed(r)
                .map(|u| self.best(t + 1, self.successor(t, i, u as usize)))
                .fold(f64::INFINITY, f64::min);
            c + m
        }
    }

    #[test]
    fn value_iteration_equals_brute_force_on_deterministic_dynamics() {
        // With deterministic dynamics, V_0(z) is the minimum over all action
        // sequences of the summed stage costs along the grid trajectory. The
        // enumeration uses each step's own first sample of the combination
        // (all N_s samples coincide); the successor map itself is checked
        // against the world frame in `affine_successor_matches_world_frame_step`.
        // Tolerance: V is stored as f32 at each of the K steps (6e-8 each).
        let cfg = deterministic_cfg();
        for mode in [MirrorMode::Reduce, MirrorMode::Independent] {
            let ctx = context(&cfg, mode);
            let g = &ctx.grid;
            let alt = 1;
            let pol = solve_altitude(&ctx, alt, &|_| {}).unwrap();
            let bf = BruteForce {
                ctx: &ctx,
                alt,
                samples: std::cell::RefCell::new(Vec::new()),
            };
            for i in (0..g.n_states()).step_by(3) {
                let want = bf.best(0, i);
                let got = pol.values[i] as f64;
                assert!(
                    (got - want).abs() <= 1e-5 * want,
                    "{mode:?} state {i}: {got} vs {want}"
                );
                // The chosen first action attains the optimum.
                let u = pol.actions[i] as usize;
                let via = ctx.cost[alt][i % g.plane()] + bf.best(1, bf.successor(0, i, u));
                assert!(
                    via <= want * (1.0 + 1e-6),
                    "{mode:?} state {i}: action {u} gives {via} > {want}"
                );
            }
        }
    }

    #[test]
    fn chunking_and_thread_count_do_not_change_bits() {
        let run = |mode: MirrorMode, chunk: usize, threads: usize| {
            let mut cfg = small_cfg();
            cfg.uncoordinated.chunk_states = chunk;
            let ctx = context(&cfg, mode);
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap();
            pool.install(|| solve_altitude(&ctx, 0, &|_| {})).unwrap()
        };
        for mode in [MirrorMode::Reduce, MirrorMode::Independent] {
            let a = run(mode, 1000, 1);
            for (chunk, threads) in [(4099, 2), (1 << 20, 2), (777, 3)] {
                let b = run(mode, chunk, threads);
                assert_eq!(bits(&a.values), bits(&b.values), "{mode:?} {chunk} {threads}");
                assert_eq!(a.actions, b.actions);
            }
        }
    }

    #[test]
    fn reduction_is_the_explicit_mirror_computation_bit_for_bit() {
        let cfg = small_cfg();
        let a = solve_altitude(&context(&cfg, MirrorMode::Reduce), 0, &|_| {}).unwrap();
        let b = solve_altitude(&context(&cfg, MirrorMode::Explicit), 0, &|_| {}).unwrap();
        assert_eq!(bits(&a.values), bits(&b.values));
        assert_eq!(a.actions, b.actions);
        // Independent draws give a different (equally valid) table.
        let c = solve_altitude(&context(&cfg, MirrorMode::Independent), 0, &|_| {}).unwrap();
        assert_ne!(bits(&a.values), bits(&c.values));
    }

    #[test]
    fn policy_is_mirror_equivariant() {
        let ctx = context(&small_cfg(), MirrorMode::Reduce);
        let g = &ctx.grid;
        let p = solve_altitude(&ctx, 1, &|_| {}).unwrap();
        let mut fixed = 0;
        for i in 0..g.n_states() {
            let m = g.mirror(i);
            assert_eq!(p.values[m].to_bits(), p.values[i].to_bits(), "state {i}");
            assert!(ctx.rolls.is_allowed(g.point(i).ir as u8, p.actions[i]));
            if m == i {
                fixed += 1; // its own mirror: any tie-break breaks equivariance
            } else {
                assert_eq!(
                    p.actions[m] as usize,
                    g.mirror_roll(p.actions[i] as usize),
                    "state {i}"
                );
            }
        }
        assert_eq!(fixed, 2 * g.speeds * g.side);
    }

    #[test]
    fn mirrored_samples_are_samples_of_the_mirrored_combination() {
        // The reduction's premise: the mirror of a sampled successor is the
        // successor of the mirrored combination under the mirrored draw
        // (mirror trajectory of the library, same airspeed and acceleration,
        // opposite turn). Equal up to the last bits of the library tables.
        let ctx = context(&small_cfg(), MirrorMode::Reduce);
        let g = &ctx.grid;
        let mut pick = Stream::new(3, Purpose::Test, &[]);
        for _ in 0..5000 {
            let (ih, ir, iv) = (pick.below(g.headings), pick.below(5), pick.below(g.speeds));
            let iu = ctx.rolls.allowed(ir as u8).nth(pick.below(3)).unwrap_or(ir as u8) as usize;
            let d = ctx.draw(ir as u8, iu as u8, g.speed(iv), &mut pick);
            let a = ctx.sample_from_draw(ih, ir, iu, iv, &d).unwrap().mirrored(g);
            let md = ctx.mirror_draw(ir, iu, &d).unwrap();
            let b = ctx
                .sample_from_draw(
                    g.mirror_heading(ih),
                    g.mirror_roll(ir),
                    g.mirror_roll(iu),
                    iv,
                    &md,
                )
                .unwrap();
            for (x, y) in [(a.ct, b.ct), (a.st, b.st), (a.ox, b.ox), (a.oy, b.oy)] {
                assert!((x - y).abs() <= 1e-6 * x.abs().max(1.0), "{a:?} {b:?}");
            }
            assert_eq!((a.heading, a.speed), (b.heading, b.speed), "{a:?} {b:?}");
        }
    }

    #[test]
    fn asymmetric_library_is_solved_without_the_reduction() {
        let cfg = small_cfg();
        let lib = RollLibrary::synthesize(&cfg).unwrap();
        // Nudge one sample of one trajectory: (15 -> 30 deg) loses its mirror.
        let csv = lib.to_csv();
        let line = csv.lines().position(|l| l.starts_with("15,30,0,1,")).unwrap();
        let csv: String = csv
            .lines()
            .enumerate()
            .map(|(i, l)| {
                if i == line {
                    let (head, phi) = l.rsplit_once(',').unwrap();
                    format!("{head},{}\n", phi.parse::<f64>().unwrap() + 0.01)
                } else {
                    format!("{l}\n")
                }
            })
            .collect();
        let bent = RollLibrary::from_csv(&csv, "bent", &cfg).unwrap();
        assert_eq!(
            UncoordinatedContext::new(&cfg, &bent).unwrap().mode,
            MirrorMode::Independent
        );
        assert!(matches!(
            UncoordinatedContext::with_mode(&cfg, &bent, MirrorMode::Reduce),
            Err(UncoordinatedError::Asymmetric(MirrorMode::Reduce))
        ));
        assert_eq!(
            UncoordinatedContext::new(&cfg, &lib).unwrap().mode,
            MirrorMode::Reduce
        );
        // A CSV round trip keeps the synthetic library's symmetry.
        let back = RollLibrary::from_csv(&lib.to_csv(), "back", &cfg).unwrap();
        assert_eq!(
            UncoordinatedContext::new(&cfg, &back).unwrap().mode,
            MirrorMode::Reduce
        );
    }

    #[test]
    fn dispatched_and_portable_accumulate_agree() {
        let ctx = context(&small_cfg(), MirrorMode::Reduce);
        let g = &ctx.grid;
        let mut rng = Stream::new(4, Purpose::Test, &[]);
        let v: Vec<f32> = (0..g.n_states())
            .map(|_| rng.uniform_in(0.0, 1e4) as f32)
            .collect();
        let mut samples = Vec::new();
        ctx.combo_samples(0, 0, (3, 1, 2, 1), &mut samples).unwrap();
        let planes: Vec<usize> = samples
            .iter()
            .map(|s| g.block(s.speed as usize, s.heading as usize, 2) * g.plane())
            .collect();
        let mut a = vec![0.0; g.plane()];
        let mut b = vec![0.0; g.plane()];
        accumulate_dispatch(&v, &planes, &samples, &ctx.gx, &ctx.gy, &mut a, g.half());
        accumulate_all(&v, &planes, &samples, &ctx.gx, &ctx.gy, &mut b, g.half());
        assert!(a.iter().zip(&b).all(|(x, y)| x.to_bits() == y.to_bits()));
        // And one position by hand.
        let p = 40;
        let want: f64 = samples
            .iter()
            .zip(&planes)
            .map(|(s, &o)| v[o + offset(&ctx, s, p)] as f64)
            .sum();
        assert_eq!(a[p], want);
    }

    #[test]
    fn run_chunk_and_assemble_reject_bad_inputs() {
        let ctx = context(&small_cfg(), MirrorMode::Reduce);
        let v3 = ctx.terminal(0).unwrap();
        let t = UncoordinatedTask {
            altitude: 0,
            k: 2,
            chunk: 0,
        };
        assert!(run_chunk(&ctx, t, &v3).is_ok());
        let bad = [
            UncoordinatedTask { altitude: 2, ..t },
            UncoordinatedTask { k: 3, ..t },
            UncoordinatedTask {
                chunk: ctx.n_chunks(),
                ..t
            },
            UncoordinatedTask { k: 1, ..t }, // needs V_2, gets V_3
            UncoordinatedTask { altitude: 1, ..t },
        ];
        for b in bad {
            assert!(
                matches!(run_chunk(&ctx, b, &v3), Err(UncoordinatedError::Task { .. })),
                "{b:?}"
            );
        }
        let mut short = v3.clone();
        short.values.pop();
        assert!(run_chunk(&ctx, t, &short).is_err());
        assert!(ctx.terminal(2).is_err());

        let chunks: Vec<ChunkResult> = ctx
            .tasks(0, 2)
            .iter()
            .map(|&t| run_chunk(&ctx, t, &v3).unwrap())
            .collect();
        assert!(assemble(&ctx, 0, 2, chunks.clone()).is_ok());
        assert!(assemble(&ctx, 0, 2, chunks[1..].to_vec()).is_err()); // missing
        let mut twice = chunks.clone();
        twice.push(chunks[0].clone());
        assert!(assemble(&ctx, 0, 2, twice).is_err());
        let mut cut = chunks.clone();
        cut[0].values.pop();
        assert!(assemble(&ctx, 0, 2, cut).is_err());
        assert!(assemble(&ctx, 0, 1, chunks.clone()).is_err());
        // Any order assembles to the same table.
        let mut rev = chunks.clone();
        rev.reverse();
        assert_eq!(
            assemble(&ctx, 0, 2, rev).unwrap(),
            assemble(&ctx, 0, 2, chunks).unwrap()
        );
    }

    fn small_policy() -> (UncoordinatedContext, UncoordinatedPolicy) {
        let mut cfg = small_cfg();
        cfg.uncoordinated.horizon = Some(2);
        let ctx = context(&cfg, MirrorMode::Reduce);
        let p = solve(&ctx, &|_| {}).unwrap();
        (ctx, p)
    }

    #[test]
    fn policy_roundtrip_and_corrupt_bytes() {
        let (_, p) = small_policy();
        let bytes = p.to_bytes().unwrap();
        let back = UncoordinatedPolicy::from_bytes(&bytes).unwrap();
        assert_eq!(back, p);
        assert_eq!(back.digest(), p.digest());
        let mut other = p.clone();
        other.provenance.crate_version = "9.9.9".into();
        assert_eq!(other.digest(), p.digest());

        assert!(matches!(
            UncoordinatedPolicy::from_bytes(b"nonsense"),
            Err(UncoordinatedError::Magic)
        ));
        let mut wrong = bytes.clone();
        wrong[8..12].copy_from_slice(&7u32.to_le_bytes());
        assert!(matches!(
            UncoordinatedPolicy::from_bytes(&wrong),
            Err(UncoordinatedError::Schema { found: 7 })
        ));
        for cut in [12, 13, 100, bytes.len() / 2, bytes.len() - 1] {
            assert!(
                matches!(
                    UncoordinatedPolicy::from_bytes(&bytes[..cut]),
                    Err(UncoordinatedError::Decode(_))
                ),
                "cut at {cut}"
            );
        }
        let mut long = bytes.clone();
        long.push(0);
        assert!(matches!(
            UncoordinatedPolicy::from_bytes(&long),
            Err(UncoordinatedError::Decode(_))
        ));
        // Flipping bytes anywhere never panics, and changed content shows in the digest.
        let mut rng = Stream::new(5, Purpose::Test, &[]);
        for _ in 0..200 {
            let mut b = bytes.clone();
            let i = 12 + rng.below(b.len() - 12);
            b[i] ^= 1 << rng.below(8);
            if let Ok(q) = UncoordinatedPolicy::from_bytes(&b) {
                assert!(q != p);
            }
        }
        // Content that decodes but is wrong is named.
        let invalid = |f: &dyn Fn(&mut UncoordinatedPolicy)| {
            let mut q = p.clone();
            f(&mut q);
            match UncoordinatedPolicy::from_bytes(&q.to_bytes().unwrap()) {
                Err(UncoordinatedError::Invalid(m)) => m,
                other => panic!("expected Invalid, got {other:?}"),
            }
        };
        assert!(invalid(&|q| q.altitudes[0].actions[0] = 4).contains("not allowed"));
        assert!(invalid(&|q| q.altitudes[1].values[5] = f32::NAN).contains("not finite"));
        assert!(invalid(&|q| {
            q.altitudes[1].values.pop();
        })
        .contains("grid states"));
        assert!(invalid(&|q| q.horizon = 5).contains("horizon"));
        assert!(invalid(&|q| q.grid.side = 11).contains("grid"));
        assert!(invalid(&|q| q.altitudes.swap(0, 1)).contains("altitude"));
    }

    #[test]
    fn strategy_applies_each_uavs_own_table() {
        let (ctx, mut p) = small_policy();
        let g = ctx.grid.clone();
        // Altitude 0 always holds; altitude 1 always steps toward -30 deg.
        for (i, a) in p.altitudes[0].actions.iter_mut().enumerate() {
            *a = g.point(i).ir as u8;
        }
        for (i, a) in p.altitudes[1].actions.iter_mut().enumerate() {
            *a = g.point(i).ir.saturating_sub(1) as u8;
        }
        let st = UncoordinatedStrategy::new(&p);
        let mut rng = Stream::new(6, Purpose::Test, &[]);
        for _ in 0..500 {
            let mut s = initial_condition(&ctx.config, &ctx.rolls, &mut rng);
            s.uav[0].roll = rng.below(5) as u8;
            s.uav[1].roll = rng.below(5) as u8;
            let a = st.decide(&s, 0, 0);
            assert_eq!(a.0, [s.uav[0].roll, s.uav[1].roll.saturating_sub(1)]);
        }
        // The solved tables are looked up at the nearest grid point.
        let (_, p) = small_policy();
        let st = UncoordinatedStrategy::new(&p);
        let s = State {
            uav: [
                UavRel {
                    x: 21.0,
                    y: -38.0,
                    psi: 0.1,
                    roll: 3,
                },
                UavRel {
                    x: -4.0,
                    y: 1e3,
                    psi: -3.0,
                    roll: 0,
                },
            ],
            v: 9.0,
        };
        let i0 = g.index(GridPoint {
            ix: 8,
            iy: 2,
            ih: 0,
            ir: 3,
            iv: 1,
        });
        let i1 = g.index(GridPoint {
            ix: 6,
            iy: 12,
            ih: 4,
            ir: 0,
            iv: 1,
        });
        assert_eq!(
            st.decide(&s, 0, 0).0,
            [p.altitudes[0].actions[i0], p.altitudes[1].actions[i1]]
        );
        assert_eq!(st.name(), "uncoordinated");
    }

    #[test]
    fn closed_loop_keeps_the_uavs_near_the_target() {
        // A coarse but full-size grid, evaluated in closed loop on the true
        // continuous dynamics against the random strategy on the same target
        // trajectories and initial conditions (common random numbers).
        // Random's costs are heavy-tailed (UAVs drift off, cost ~ rho^4), so
        // the comparison is a sign test: under "no difference" the number of
        // runs where uncoordinated is cheaper is Binomial(100, 1/2), and
        // P(>= 90) < 1e-15. Its own mean must also stay below the ~95 m^2 of
        // the naive turn-toward-the-target rule (SPEC 6) by 5 standard errors.
        let mut cfg = Config::preset("quick").unwrap();
        cfg.roll_library.trajectories = 20;
        cfg.uncoordinated = UncoordinatedConfig {
            position_max: 225.0,
            position_step: 15.0,
            heading_step_deg: 30.0,
            speed_step: 4.0,
            samples: 30,
            horizon: Some(6),
            chunk_states: 8192,
        };
        let lib = RollLibrary::synthesize(&cfg).unwrap();
        let ctx = UncoordinatedContext::new(&cfg, &lib).unwrap();
        let p = solve(&ctx, &|_| {}).unwrap();
        let kernel = TransitionKernel::new(&cfg, &lib);
        let rolls = RollSet::from_config(&cfg);
        let init = |_: u64, rng: &mut Stream| initial_condition(&cfg, &rolls, rng);
        let (runs, steps, warmup) = (100, 150, 30);
        let unc = simulate_runs(
            &kernel,
            &UncoordinatedStrategy::new(&p),
            9,
            runs,
            steps,
            warmup,
            &init,
        );
        let random = RandomStrategy {
            rolls: rolls.clone(),
            seed: 9,
        };
        let rnd = simulate_runs(&kernel, &random, 9, runs, steps, warmup, &init);
        let better = unc
            .iter()
            .zip(&rnd)
            .filter(|(a, b)| a.mean_cost < b.mean_cost)
            .count();
        let (um, se) = crate::closed_loop::mean_and_se(&unc);
        let (rm, _) = crate::closed_loop::mean_and_se(&rnd);
        eprintln!("uncoordinated {um:.1} m^2 (se {se:.1}), random {rm:.3e}, uncoordinated cheaper in {better}/{runs} runs");
        assert!(better >= 90, "{better}");
        assert!(um + 5.0 * se < 95.0, "{um} (se {se})");
    }

    /// The quick preset end to end, timed (`cargo test -p tandem-shared --lib
    /// --release quick_preset_solve -- --ignored --nocapture`): solve time,
    /// throughput, and the closed-loop cost of the policy on the preset's
    /// steady-state protocol.
    #[test]
    #[ignore = "minutes; run by hand to size the quick preset"]
    fn quick_preset_solve() {
        let cfg = Config::preset("quick").unwrap();
        let lib = RollLibrary::synthesize(&cfg).unwrap();
        let ctx = UncoordinatedContext::new(&cfg, &lib).unwrap();
        let t = std::time::Instant::now();
        let p = solve(&ctx, &|_| {}).unwrap();
        let secs = t.elapsed().as_secs_f64();
        let lookups = 2 * ctx.horizon as u64 * ctx.lookups_per_step();
        eprintln!(
            "quick: {} states ({} computed), K = {}, N_s = {}: solved in {secs:.1} s on {} threads, {:.3e} lookups/s",
            ctx.grid.n_states(),
            ctx.computed_states(),
            ctx.horizon,
            ctx.samples,
            rayon::current_num_threads(),
            lookups as f64 / secs
        );
        let kernel = TransitionKernel::new(&cfg, &lib);
        let rolls = RollSet::from_config(&cfg);
        let init = |_: u64, rng: &mut Stream| initial_condition(&cfg, &rolls, rng);
        let e = &cfg.evaluation;
        let r = simulate_runs(
            &kernel,
            &UncoordinatedStrategy::new(&p),
            cfg.seed,
            e.runs,
            e.steps,
            e.warmup,
            &init,
        );
        let (m, se) = crate::closed_loop::mean_and_se(&r);
        eprintln!(
            "quick uncoordinated closed loop: {m:.2} m^2 (se {se:.2}) over {} runs",
            e.runs
        );
    }

    #[test]
    fn job_blobs_roundtrip_and_results_are_validated() {
        let cfg = small_cfg();
        let ctx = context(&cfg, MirrorMode::Reduce);
        let k = ctx.horizon - 1;
        let v = ctx.terminal(1).unwrap();
        let tasks = ctx.tasks(1, k);
        assert!(tasks.len() > 2, "several chunks per step");
        let results: Vec<ChunkResult> = tasks.iter().map(|&t| run_chunk(&ctx, t, &v).unwrap()).collect();
        for r in &results {
            ctx.check_result(r, k).unwrap();
            assert_eq!(r.values.len(), ctx.chunk_len(r.task.chunk));
            assert!(r.values.len() * 5 <= ctx.max_chunk_bytes());
        }
        // Checkpoint batch round trip.
        let batch = ChunkBatch {
            k,
            results: results.clone(),
        };
        assert_eq!(ChunkBatch::from_bytes(&batch.to_bytes().unwrap()).unwrap(), batch);
        assert!(matches!(
            ChunkBatch::from_bytes(b"TANDEMF\x01\x01\0\0\0"),
            Err(UncoordinatedError::Magic)
        ));
        let mut cut = batch.to_bytes().unwrap();
        cut.truncate(cut.len() - 3);
        assert!(matches!(
            ChunkBatch::from_bytes(&cut),
            Err(UncoordinatedError::Decode(_))
        ));
        // Each kind of malformed result is refused, naming the task.
        let expect = |f: &dyn Fn(&mut ChunkResult), step: usize, what: &str| {
            let mut r = results[1].clone();
            f(&mut r);
            let e = ctx.check_result(&r, step).unwrap_err().to_string();
            assert!(e.contains(what) && e.contains("chunk: 1"), "{what}: {e}");
        };
        expect(&|r| r.values.truncate(r.values.len() - 1), k, "values and");
        expect(&|r| r.actions.push(0), k, "values and");
        expect(&|r| r.values[3] = f32::NAN, k, "not finite");
        expect(&|r| r.actions[0] = 200, k, "not allowed");
        expect(&|_| {}, k - 1, "not a task of step");
        expect(&|r| r.task.altitude = 2, k, "altitude index");
        let mut r = results[0].clone();
        r.task.chunk = ctx.n_chunks();
        assert!(ctx.check_result(&r, k).is_err());
        // The assembled table and the step index round trip; a table is
        // checked against the altitude and step it is read for.
        let table = assemble(&ctx, 1, k, results).unwrap();
        let bytes = table.to_bytes().unwrap();
        assert_eq!(ctx.decode_table(&bytes, 1, k).unwrap(), table);
        assert!(ctx.decode_table(&bytes, 0, k).is_err());
        assert!(ctx.decode_table(&bytes, 1, k - 1).is_err());
        let mut bad = table.clone();
        bad.values[7] = f32::INFINITY;
        let e = ctx
            .decode_table(&bad.to_bytes().unwrap(), 1, k)
            .unwrap_err()
            .to_string();
        assert!(e.contains("state 7"), "{e}");
        let idx = StepTables {
            k,
            tables: [crate::store::sha256_hex(b"a"), crate::store::sha256_hex(b"b")],
        };
        assert_eq!(StepTables::from_bytes(&idx.to_bytes().unwrap(), k).unwrap(), idx);
        assert!(StepTables::from_bytes(&idx.to_bytes().unwrap(), k + 1).is_err());
        let junk = StepTables {
            k,
            tables: ["../x".into(), idx.tables[1].clone()],
        };
        assert!(StepTables::from_bytes(&junk.to_bytes().unwrap(), k).is_err());
    }
}
