//! The uncoordinated job's context and the types of its tasks: the grid
//! samples drawn once per (heading, roll, action, speed), the value tables,
//! a chunk task and its result, and why a job or a result is refused.

use super::grid::*;
use crate::model::config::{Config, ConfigError};
use crate::model::roll::RollSet;
use crate::model::target::TargetModel;
use crate::model::uav::UavModel;
use serde::{Deserialize, Serialize};

/// Version of the uncoordinated policy file schema; bump on any incompatible
/// change (2: the config is embedded as TOML text, like policy schema 2).
pub const UNCOORDINATED_SCHEMA: u32 = 2;
pub(super) const MAGIC: &[u8; 8] = b"TANDEMU\x01";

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
pub(super) struct WorkBlock {
    pub(super) block: u32,
    /// A prefix of the block's plane.
    pub(super) positions: u32,
    pub(super) start: u64,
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
    pub(super) rolls: RollSet,
    pub(super) uav: UavModel,
    pub(super) target: TargetModel,
    /// Per library pair slot, the mirror permutation of its trajectories
    /// (`Some` exactly when the library is mirror-symmetric).
    pub(super) mirror_perm: Option<Vec<Vec<u32>>>,
    pub(super) work: Vec<WorkBlock>,
    pub(super) computed: u64,
    pub(super) chunk_states: u64,
    /// Grid-unit coordinates of each plane position.
    pub(super) gx: Vec<f32>,
    pub(super) gy: Vec<f32>,
    /// `trace(P_j)` at each plane position, per altitude index.
    pub(super) cost: [Vec<f64>; 2],
}
