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

mod blob;
mod grid;
mod policy;
mod problem;
mod sampler;
mod solve;
mod strategy;
#[cfg(test)]
pub(crate) mod tests;

use blob::{decode_blob, encode_blob};
pub use blob::{ChunkBatch, StepTables};
pub use grid::{GridPoint, GridSpec};
pub use policy::UncoordinatedPolicy;
pub use problem::{NextTables, UncoordinatedStep};
use sampler::*;
pub use solve::{action_values, assemble, run_chunk, solve, solve_altitude, AltitudePolicy};
pub use strategy::UncoordinatedStrategy;
