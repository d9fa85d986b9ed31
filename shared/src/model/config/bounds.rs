//! The static upper bound of every integer (size) field: the [`SIZES`]
//! table. A size sets how much is allocated and computed, so a typo
//! (`horizon = 1000000000`) must fail at load, naming the field, before
//! anything is allocated. The bounds are constants, not the machine's
//! memory: a config's validity must not depend on where it is read, since
//! its hash names the job. Each is far above the `paper` preset.

/// A size field's bound: `1..=max` (zero is refused by the rules).
#[derive(Debug, Clone, Copy)]
pub struct SizeBound {
    /// TOML path; for an array, every element (`partition.cells[i]`).
    pub field: &'static str,
    pub max: u64,
    /// Why this bound, as the docs' table says it.
    pub why: &'static str,
}

/// Horizon of any job, in steps: 66x the paper's 15 (K of a stationary
/// policy converges in tens of steps); steps are allocated per period.
pub const MAX_HORIZON: u64 = 1000;
/// Roll trajectories per (r, u) pair: 100x the paper's 100.
pub const MAX_TRAJECTORIES: u64 = 10_000;
/// Cells along the heading and speed coordinates (the position ones are
/// 1 or 2, sign splits): 32x the paper's 4, 16x standard's 8.
pub const MAX_CELLS_PER_AXIS: u64 = 128;
/// Cells in all, the product of `partition.cells`: 128x the paper's 512.
pub const MAX_CELLS: u64 = 1 << 16;
/// Mesh points per cell: 100x the paper's 10,000.
pub const MAX_POINTS_PER_CELL: u64 = 1_000_000;
/// Mesh points in all (cells x points per cell): 26x the paper's 5.1 M.
pub const MAX_MESH_POINTS: u64 = 1 << 27;
/// Runs of an evaluation (steady-state and transient each): 200x the
/// paper's 50,000.
pub const MAX_RUNS: u64 = 10_000_000;
/// Steps of one closed-loop run: 100,000 periods (55 hours at Ts = 2 s),
/// 277x the paper's 360.
pub const MAX_STEPS: u64 = 100_000;
/// Samples per action of the greedy baseline: 625x the paper's 16.
pub const MAX_GREEDY_SAMPLES: u64 = 10_000;
/// Successors per (grid state, action) of the uncoordinated baseline:
/// 1000x the paper's 1,000 (each thread holds one combination's samples).
pub const MAX_UNCOORDINATED_SAMPLES: u64 = 1_000_000;
/// Grid states per uncoordinated task: 16x the paper's 65,536 (the
/// coordinator also refuses a chunk whose result exceeds a submission).
pub const MAX_CHUNK_STATES: u64 = 1 << 20;

/// Every integer field but `seed` (a stream key, not a size).
pub const SIZES: &[SizeBound] = &[
    b("timing.horizon", MAX_HORIZON, "steps of the backward pass"),
    b("roll_library.trajectories", MAX_TRAJECTORIES, "per (r, u) pair"),
    b(
        "partition.cells[0]",
        2,
        "position coordinates are split by sign: 1 or 2 cells",
    ),
    b(
        "partition.cells[1]",
        2,
        "position coordinates are split by sign: 1 or 2 cells",
    ),
    b("partition.cells[2]", MAX_CELLS_PER_AXIS, "heading cells"),
    b(
        "partition.cells[3]",
        2,
        "position coordinates are split by sign: 1 or 2 cells",
    ),
    b(
        "partition.cells[4]",
        2,
        "position coordinates are split by sign: 1 or 2 cells",
    ),
    b("partition.cells[5]", MAX_CELLS_PER_AXIS, "heading cells"),
    b("partition.cells[6]", MAX_CELLS_PER_AXIS, "speed cells"),
    b(
        "partition.points_per_cell",
        MAX_POINTS_PER_CELL,
        "mesh points per cell",
    ),
    b("evaluation.runs", MAX_RUNS, "steady-state runs"),
    b("evaluation.steps", MAX_STEPS, "steps per run"),
    b("evaluation.warmup", MAX_STEPS, "and below evaluation.steps"),
    b("evaluation.transient_runs", MAX_RUNS, "transient runs"),
    b("evaluation.greedy_samples", MAX_GREEDY_SAMPLES, "per action"),
    b(
        "uncoordinated.samples",
        MAX_UNCOORDINATED_SAMPLES,
        "per state and action",
    ),
    b("uncoordinated.horizon", MAX_HORIZON, "steps"),
    b(
        "uncoordinated.chunk_states",
        MAX_CHUNK_STATES,
        "grid states per task",
    ),
    b("iteration.horizon", MAX_HORIZON, "periods per path"),
];

const fn b(field: &'static str, max: u64, why: &'static str) -> SizeBound {
    SizeBound { field, max, why }
}

impl SizeBound {
    /// The entry for a path as errors name it.
    pub fn of(path: &str) -> Option<&'static SizeBound> {
        SIZES.iter().find(|s| s.field == path)
    }
}
