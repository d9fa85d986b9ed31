//! The k-d partition of the mesh (SPEC 6, "Partitions") and the cell lookup
//! of "Evaluation of Q_k".
//!
//! Tree order. The position sign splits come first: they select the kept
//! quadrant combination `k` (index into [`Partition::kept_pairs`]). Within
//! a combination the remaining coordinates are split into equal-count
//! quantile groups in the order of `chi`: psir1 into `L_2` groups, each of
//! those by psir2 into `L_5`, each of those by v into `L_6`. A coordinate
//! with `L = 1` is not split. Every cell holds exactly `m` points.
//!
//! Cell numbering. Cells are numbered densely, combination first, then the
//! groups in lexicographic order: with `(g2, g5, g6)` the group indices
//! (0-based, increasing in the coordinate),
//! `id = k * (L_2 L_5 L_6) + (g2 * L_5 + g5) * L_6 + g6`.
//! [`Partition::new`] reorders the mesh so that cell `id`'s points are
//! `mesh.points()[id * m .. (id + 1) * m]` ([`Partition::cell_range`]).
//!
//! Lookup. `x` goes to the upper side of a threshold `t` iff `x >= t`; a
//! threshold lies strictly above the last point of the lower group and at
//! or below the first of the upper, so every mesh point looks up into the
//! cell it was assigned to (except when two points tie exactly at a group
//! boundary, a probability-zero event for the continuous draws, where the
//! lower one looks up into the upper cell). NaN coordinates never panic:
//! they count as positive for the sign splits and fall in the lowest
//! quantile group, and [`CellBox::clamp`] maps them to the box's lower edge.

use crate::model::config::{Config, Symmetry};
use crate::regress::mesh::{
    cells_per_combo, check_cells, combo_index, kept_pairs, position_cells, symmetry_name, Mesh, MeshError,
    QUANTILE_COORDS,
};
use serde::{Deserialize, Serialize};
use std::cmp::Ordering;
use std::ops::Range;

/// Dense cell index, `0..n_cells`.
pub type CellId = u32;

/// Version of the [`PartitionSpec`] layout.
pub const SPEC_FORMAT: u32 = 1;

/// Marks a quadrant combination that is not kept.
const NOT_KEPT: u32 = u32::MAX;

/// A cell's domain: the bounding box of its mesh points.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CellBox {
    pub lo: [f64; 7],
    pub hi: [f64; 7],
}

impl CellBox {
    /// The box of a non-empty point set.
    fn bounding(points: &[[f64; 7]]) -> Self {
        let mut b = CellBox {
            lo: [f64::INFINITY; 7],
            hi: [f64::NEG_INFINITY; 7],
        };
        for p in points {
            for (j, &x) in p.iter().enumerate() {
                b.lo[j] = b.lo[j].min(x);
                b.hi[j] = b.hi[j].max(x);
            }
        }
        b
    }

    #[inline]
    pub fn contains(&self, chi: &[f64; 7]) -> bool {
        (0..7).all(|j| self.lo[j] <= chi[j] && chi[j] <= self.hi[j])
    }

    /// Coordinate-wise clamp into the box: the nearest point of the box in
    /// every p-norm. `max` before `min` so a NaN coordinate becomes `lo`
    /// (`f64::max` returns the non-NaN operand) and the result is always
    /// inside the box.
    #[inline]
    pub fn clamp(&self, chi: &[f64; 7]) -> [f64; 7] {
        std::array::from_fn(|j| chi[j].max(self.lo[j]).min(self.hi[j]))
    }
}

/// Everything needed to rebuild a [`Partition`] without its mesh (what a
/// policy file carries). Layout of `thresholds[l]` (level `l` splits
/// coordinate `[2, 5, 6][l]` into `L = cells[[2, 5, 6][l]]` groups): one
/// run of `L - 1` non-decreasing thresholds per tree node, nodes ordered by
/// combination then by the group indices of the levels above (lexicographic),
/// so `n_kept * (product of L over levels above) * (L - 1)` values in all.
/// `boxes[id]` is cell `id`'s domain.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PartitionSpec {
    /// [`SPEC_FORMAT`].
    pub format: u32,
    /// `L` along each coordinate of `chi`.
    pub cells: [usize; 7],
    /// `m` (informational for lookups; fixes [`Partition::cell_range`]).
    pub points_per_cell: usize,
    pub symmetry: Symmetry,
    /// Kept position-cell pairs in combination order; must equal
    /// [`crate::regress::mesh::kept_pairs`] of `cells` and `symmetry`.
    pub kept: Vec<(u8, u8)>,
    pub thresholds: [Vec<f64>; 3],
    /// Last so that TOML can write it as an array of tables.
    pub boxes: Vec<CellBox>,
}

/// A partition that cannot be built or rebuilt.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PartitionError {
    #[error(transparent)]
    Mesh(#[from] MeshError),
    #[error("mesh does not match the configuration: {0}")]
    MeshMismatch(String),
    #[error("partition spec field `{field}`: {rule}")]
    Spec { field: String, rule: String },
}

fn spec_err(field: impl Into<String>, rule: impl Into<String>) -> PartitionError {
    PartitionError::Spec {
        field: field.into(),
        rule: rule.into(),
    }
}

/// The k-d partition: lookup of a state's cell, cell domains, and (when
/// built from a mesh) the index range of each cell's points.
#[derive(Debug, Clone, PartialEq)]
pub struct Partition {
    cells: [usize; 7],
    points_per_cell: usize,
    symmetry: Symmetry,
    kept: Vec<(u8, u8)>,
    /// `pos_cell[uav][x < 0][y < 0]`: 0-based position cell.
    pos_cell: [[[u8; 2]; 2]; 2],
    /// Position cells of UAV 2.
    n2: usize,
    /// Combination index -> kept index, or [`NOT_KEPT`].
    combo_slot: [u32; 16],
    /// Groups per quantile level (L of coordinates 2, 5, 6).
    split: [usize; 3],
    /// Tree nodes per combination at each level: 1, L_2, L_2 L_5.
    nodes: [usize; 3],
    per_combo: usize,
    thresholds: [Vec<f64>; 3],
    /// `thresholds` again, each node's run padded to [`PAD`] (see
    /// [`Padded`]); built with them in [`Partition::with_cells`].
    padded: Padded,
    boxes: Vec<CellBox>,
}

/// What [`Partition::cells_of`] writes for a state outside the kept cells.
pub const NO_CELL: u32 = u32::MAX;

/// The group of `x` at a padded tree node: how many of the node's
/// thresholds it reaches (`x >= NaN` is false, so padding counts nothing;
/// a node past the table, as at a level of one group, counts 0).
#[inline(always)]
fn padded_group(level: &[[f64; PAD]], node: usize, x: f64) -> usize {
    let t = level.get(node).unwrap_or(&[f64::NAN; PAD]);
    (x >= t[0]) as usize + (x >= t[1]) as usize + (x >= t[2]) as usize + (x >= t[3]) as usize
}

/// Thresholds per tree node in the padded table: a level of up to
/// `PAD + 1` groups (every preset's, and every split the paper uses).
const PAD: usize = 4;

/// Each tree node's thresholds at each level, padded with NaN to [`PAD`]
/// (`x >= NaN` is false, so a padded node counts exactly what its own run
/// counts): the group of a coordinate is four comparisons with no loop
/// bound to mispredict. The lookup with a loop per level was 11% of a
/// paper training step (measured), for a handful of comparisons. Empty
/// (`levels` None) where some level splits in more than `PAD + 1` groups:
/// the lookup then walks the runs.
#[derive(Debug, Clone, Default)]
struct Padded {
    levels: Option<[Vec<[f64; PAD]>; 3]>,
}

impl Padded {
    fn new(split: &[usize; 3], thresholds: &[Vec<f64>; 3]) -> Self {
        if split.iter().any(|&n| n == 0 || n > PAD + 1) {
            return Padded { levels: None };
        }
        let levels = std::array::from_fn(|l| {
            let w = split[l] - 1;
            match w {
                // One group: no thresholds, and `nodes` entries are not
                // needed (every comparison reads padding).
                0 => Vec::new(),
                _ => thresholds[l]
                    .chunks_exact(w)
                    .map(|run| std::array::from_fn(|j| run.get(j).copied().unwrap_or(f64::NAN)))
                    .collect(),
            }
        });
        Padded { levels: Some(levels) }
    }
}

/// A cache of `thresholds`: equal when their bits are (NaN padding is not
/// equal to itself as a float).
impl PartialEq for Padded {
    fn eq(&self, other: &Self) -> bool {
        match (&self.levels, &other.levels) {
            (None, None) => true,
            (Some(a), Some(b)) => a.iter().zip(b).all(|(x, y)| {
                x.len() == y.len()
                    && x.iter()
                        .flatten()
                        .zip(y.iter().flatten())
                        .all(|(p, q)| p.to_bits() == q.to_bits())
            }),
            _ => false,
        }
    }
}

impl Partition {
    /// Partitions a mesh generated from `cfg` (checked), reordering its
    /// points in place so that each cell's points are contiguous, in cell
    /// order. Deterministic; running it again on the reordered mesh gives
    /// the same partition and order.
    pub fn new(cfg: &Config, mesh: &mut Mesh) -> Result<Self, PartitionError> {
        let p = &cfg.partition;
        let mismatch = |what: &str, a: String, b: String| {
            Err(PartitionError::MeshMismatch(format!(
                "{what}: config {a}, mesh {b}"
            )))
        };
        if p.cells != *mesh.cells() {
            return mismatch(
                "partition.cells",
                format!("{:?}", p.cells),
                format!("{:?}", mesh.cells()),
            );
        }
        if p.points_per_cell != mesh.points_per_cell() {
            return mismatch(
                "partition.points_per_cell",
                p.points_per_cell.to_string(),
                mesh.points_per_cell().to_string(),
            );
        }
        if cfg.regression.symmetry != mesh.symmetry() {
            return mismatch(
                "regression.symmetry",
                symmetry_name(cfg.regression.symmetry).into(),
                symmetry_name(mesh.symmetry()).into(),
            );
        }
        if cfg.seed != mesh.seed() {
            return mismatch("seed", cfg.seed.to_string(), mesh.seed().to_string());
        }

        let part = Self::skeleton(p.cells, p.points_per_cell, cfg.regression.symmetry)?;
        if mesh.kept_pairs() != part.kept.as_slice() {
            return Err(PartitionError::MeshMismatch(
                "kept quadrant combinations differ".into(),
            ));
        }
        let n_kept = part.kept.len();
        let per = mesh.points_per_combo();
        if per != part.per_combo * part.points_per_cell || mesh.len() != n_kept * per {
            return Err(PartitionError::MeshMismatch(format!(
                "{} points in {n_kept} combinations of {per}, expected {} per combination",
                mesh.len(),
                part.per_combo * part.points_per_cell
            )));
        }
        let split = part.split;
        let mut thresholds: [Vec<f64>; 3] = Default::default();
        let mut boxes = Vec::with_capacity(n_kept * part.per_combo);
        for block in mesh.points_mut().chunks_mut(per) {
            split_level(block, 0, &split, &mut thresholds, &mut boxes);
        }
        Ok(part.with_cells(thresholds, boxes))
    }

    /// Generates the mesh of `cfg` and partitions it.
    pub fn build(cfg: &Config) -> Result<(Mesh, Self), PartitionError> {
        let mut mesh = Mesh::generate(cfg)?;
        let part = Self::new(cfg, &mut mesh)?;
        Ok((mesh, part))
    }

    /// The skeleton with its thresholds (and their padded table, which is
    /// derived from them and set nowhere else) and boxes.
    fn with_cells(mut self, thresholds: [Vec<f64>; 3], boxes: Vec<CellBox>) -> Self {
        self.padded = Padded::new(&self.split, &thresholds);
        self.thresholds = thresholds;
        self.boxes = boxes;
        self
    }

    /// Everything but thresholds and boxes, from L, m and the symmetry mode.
    fn skeleton(cells: [usize; 7], m: usize, symmetry: Symmetry) -> Result<Self, PartitionError> {
        check_cells(&cells)?;
        let kept = kept_pairs(&cells, symmetry)?;
        let per_combo = cells_per_combo(&cells)
            .filter(|&c| {
                c.checked_mul(kept.len())
                    .is_some_and(|n| u32::try_from(n).is_ok_and(|n| n < NOT_KEPT))
            })
            .ok_or_else(|| spec_err("cells", format!("{cells:?} gives more than 2^32 cells")))?;
        let table = |lx: usize, ly: usize| {
            let mut t = [[0u8; 2]; 2];
            for (nx, row) in t.iter_mut().enumerate() {
                for (ny, v) in row.iter_mut().enumerate() {
                    let x = if nx == 1 { -1.0 } else { 1.0 };
                    let y = if ny == 1 { -1.0 } else { 1.0 };
                    *v = crate::regress::mesh::position_cell(x, y, lx, ly) - 1;
                }
            }
            t
        };
        let mut combo_slot = [NOT_KEPT; 16];
        for (k, &(c1, c2)) in kept.iter().enumerate() {
            combo_slot[combo_index(&cells, c1, c2)] = k as u32;
        }
        let split = QUANTILE_COORDS.map(|c| cells[c]);
        Ok(Partition {
            cells,
            points_per_cell: m,
            symmetry,
            kept,
            pos_cell: [table(cells[0], cells[1]), table(cells[3], cells[4])],
            n2: position_cells(cells[3], cells[4]),
            combo_slot,
            split,
            nodes: [1, split[0], split[0] * split[1]],
            per_combo,
            thresholds: Default::default(),
            padded: Padded::default(),
            boxes: Vec::new(),
        })
    }

    /// The serialisable form; [`Partition::from_spec`] rebuilds an equal
    /// partition from it.
    pub fn spec(&self) -> PartitionSpec {
        PartitionSpec {
            format: SPEC_FORMAT,
            cells: self.cells,
            points_per_cell: self.points_per_cell,
            symmetry: self.symmetry,
            kept: self.kept.clone(),
            thresholds: self.thresholds.clone(),
            boxes: self.boxes.clone(),
        }
    }

    /// Rebuilds a partition from its spec, checking every field.
    pub fn from_spec(spec: PartitionSpec) -> Result<Self, PartitionError> {
        if spec.format != SPEC_FORMAT {
            return Err(spec_err(
                "format",
                format!(
                    "unsupported format {} (this build reads {SPEC_FORMAT})",
                    spec.format
                ),
            ));
        }
        let part = Self::skeleton(spec.cells, spec.points_per_cell, spec.symmetry).map_err(|e| match e {
            PartitionError::Mesh(MeshError::Invalid { field, rule }) => {
                spec_err(field.replace("partition.", "").replace("regression.", ""), rule)
            }
            other => other,
        })?;
        if spec.points_per_cell == 0 {
            return Err(spec_err("points_per_cell", "must be at least 1"));
        }
        if spec.kept != part.kept {
            return Err(spec_err(
                "kept",
                format!(
                    "must be {:?} for cells {:?} and symmetry `{}`, got {:?}",
                    part.kept,
                    spec.cells,
                    symmetry_name(spec.symmetry),
                    spec.kept
                ),
            ));
        }
        let n_kept = part.kept.len();
        for l in 0..3 {
            let field = format!("thresholds[{l}]");
            let t = &spec.thresholds[l];
            let w = part.split[l] - 1;
            let want = n_kept * part.nodes[l] * w;
            if t.len() != want {
                return Err(spec_err(
                    field,
                    format!("must hold {want} values, got {}", t.len()),
                ));
            }
            if let Some(i) = t.iter().position(|x| !x.is_finite()) {
                return Err(spec_err(
                    format!("{field}[{i}]"),
                    format!("must be finite, got {}", t[i]),
                ));
            }
            if w > 1 {
                for (node, run) in t.chunks(w).enumerate() {
                    if let Some(j) = run.windows(2).position(|p| p[0] > p[1]) {
                        return Err(spec_err(
                            format!("{field}[{}]", node * w + j + 1),
                            format!(
                                "thresholds of a node must be non-decreasing ({} > {})",
                                run[j],
                                run[j + 1]
                            ),
                        ));
                    }
                }
            }
        }
        let n_cells = n_kept * part.per_combo;
        if spec.boxes.len() != n_cells {
            return Err(spec_err(
                "boxes",
                format!("must hold {n_cells} boxes, got {}", spec.boxes.len()),
            ));
        }
        for (i, b) in spec.boxes.iter().enumerate() {
            for j in 0..7 {
                let (lo, hi) = (b.lo[j], b.hi[j]);
                if !lo.is_finite() || !hi.is_finite() {
                    return Err(spec_err(
                        format!("boxes[{i}]"),
                        format!("coordinate {j} must be finite, got [{lo}, {hi}]"),
                    ));
                }
                if lo > hi {
                    return Err(spec_err(
                        format!("boxes[{i}]"),
                        format!("coordinate {j}: lo {lo} exceeds hi {hi}"),
                    ));
                }
            }
        }
        Ok(part.with_cells(spec.thresholds, spec.boxes))
    }

    /// Number of cells, `n_kept * L_2 * L_5 * L_6`.
    #[inline]
    pub fn n_cells(&self) -> usize {
        self.boxes.len()
    }

    /// The cell of `chi`, or `None` when its quadrant combination is not
    /// kept (canonicalise first). No allocation; a handful of comparisons.
    #[inline(always)]
    pub fn cell_of(&self, chi: &[f64; 7]) -> Option<CellId> {
        let slot = self.combo_root(chi[0], chi[1], chi[3], chi[4]);
        if slot == NOT_KEPT {
            return None;
        }
        // Global node index at each level: node' = node * L + group, which
        // after the last level is the dense cell id (k * per_combo + path).
        let mut node = slot as usize;
        match &self.padded.levels {
            Some(levels) => {
                for (l, level) in levels.iter().enumerate() {
                    node = node * self.split[l] + padded_group(level, node, chi[QUANTILE_COORDS[l]]);
                }
            }
            None => {
                for l in 0..3 {
                    let n = self.split[l];
                    let w = n - 1;
                    let x = chi[QUANTILE_COORDS[l]];
                    let g: usize = match self.thresholds[l].get(node * w..node * w + w) {
                        Some(t) => t.iter().map(|&t| (x >= t) as usize).sum(),
                        None => 0, // unreachable for a validated partition
                    };
                    node = node * n + g;
                }
            }
        }
        Some(node as CellId)
    }

    /// The kept index of the position cells of `(x1, y1)` and `(x2, y2)`
    /// (the root of the tree below), or [`NOT_KEPT`].
    #[inline(always)]
    fn combo_root(&self, x1: f64, y1: f64, x2: f64, y2: f64) -> u32 {
        let c1 = self.pos_cell[0][(x1 < 0.0) as usize][(y1 < 0.0) as usize] as usize;
        let c2 = self.pos_cell[1][(x2 < 0.0) as usize][(y2 < 0.0) as usize] as usize;
        self.combo_slot[c1 * self.n2 + c2]
    }

    /// [`Partition::cell_of`] of many states: `out[i]` is `chi[i]`'s cell,
    /// or [`NO_CELL`]. Same cells bit for bit, but level by level across
    /// the batch: one state's descent is a chain of dependent loads and
    /// compares (20% of the decision loop, measured), and the short loop of
    /// one level lets the CPU overlap the chains of many states. A level of
    /// one group is skipped (its group is always 0).
    pub fn cells_of(&self, chi: &[[f64; 7]], out: &mut Vec<u32>) {
        out.clear();
        let Some(levels) = &self.padded.levels else {
            // Wide splits: one state at a time, walking the runs.
            out.extend(chi.iter().map(|x| self.cell_of(x).unwrap_or(NO_CELL)));
            return;
        };
        out.extend(chi.iter().map(|x| match self.combo_root(x[0], x[1], x[3], x[4]) {
            NOT_KEPT => NO_CELL,
            k => k,
        }));
        for (l, level) in levels.iter().enumerate() {
            let split = self.split[l];
            if split == 1 {
                continue;
            }
            let c = QUANTILE_COORDS[l];
            for (node, x) in out.iter_mut().zip(chi) {
                let g = padded_group(level, *node as usize, x[c]) as u32;
                // NO_CELL stays NO_CELL (as a select: rare, unpredictable).
                *node = if *node == NO_CELL {
                    NO_CELL
                } else {
                    *node * split as u32 + g
                };
            }
        }
    }

    /// [`Partition::cell_of`] walking each node's run of thresholds (the
    /// lookup without the padded table; what the tests compare it with).
    #[cfg(test)]
    fn cell_of_by_runs(&self, chi: &[f64; 7]) -> Option<CellId> {
        let padded = Padded { levels: None };
        Partition {
            padded,
            ..self.clone()
        }
        .cell_of(chi)
    }

    /// The cell of `chi` and `chi` clamped into that cell's domain: what
    /// evaluating `Q_k` needs. `None` as for [`Partition::cell_of`].
    #[inline]
    pub fn locate(&self, chi: &[f64; 7]) -> Option<(CellId, [f64; 7])> {
        let c = self.cell_of(chi)?;
        Some((c, self.boxes[c as usize].clamp(chi)))
    }

    /// Domain of cell `id`. Panics if `id >= n_cells()`.
    #[inline]
    pub fn cell_box(&self, id: CellId) -> &CellBox {
        &self.boxes[id as usize]
    }

    /// All domains, in cell order.
    pub fn boxes(&self) -> &[CellBox] {
        &self.boxes
    }

    /// The smallest box holding every cell's domain: the policy's domain
    /// along each coordinate of canonical `chi` (where its fits are data,
    /// not extrapolation).
    pub fn hull(&self) -> CellBox {
        let mut h = CellBox {
            lo: [f64::INFINITY; 7],
            hi: [f64::NEG_INFINITY; 7],
        };
        for b in &self.boxes {
            for j in 0..7 {
                h.lo[j] = h.lo[j].min(b.lo[j]);
                h.hi[j] = h.hi[j].max(b.hi[j]);
            }
        }
        h
    }

    /// `chi` clamped into cell `id`'s domain (nearest point of the box).
    #[inline]
    pub fn clamp(&self, id: CellId, chi: &[f64; 7]) -> [f64; 7] {
        self.cell_box(id).clamp(chi)
    }

    /// Index range of cell `id`'s points in the mesh reordered by
    /// [`Partition::new`]: `id * m .. (id + 1) * m`. Meaningless for a
    /// partition rebuilt from a spec without its mesh.
    #[inline]
    pub fn cell_range(&self, id: CellId) -> Range<usize> {
        let a = id as usize * self.points_per_cell;
        a..a + self.points_per_cell
    }

    /// Position-cell pair (quadrants when all position L are 2) of cell `id`.
    #[inline]
    pub fn cell_pair(&self, id: CellId) -> (u8, u8) {
        self.kept[id as usize / self.per_combo]
    }

    /// Kept position-cell pairs, in combination order.
    pub fn kept_pairs(&self) -> &[(u8, u8)] {
        &self.kept
    }

    /// Cells per quadrant combination, `L_2 L_5 L_6`.
    pub fn cells_per_combo(&self) -> usize {
        self.per_combo
    }

    /// `L` along each coordinate of `chi`.
    pub fn cells(&self) -> &[usize; 7] {
        &self.cells
    }

    /// `m`.
    pub fn points_per_cell(&self) -> usize {
        self.points_per_cell
    }

    pub fn symmetry(&self) -> Symmetry {
        self.symmetry
    }
}

/// Total order on points: coordinate `c` first, the rest lexicographically,
/// so the sorted order (hence the cells' contents and order) is unique.
fn cmp_on(c: usize, a: &[f64; 7], b: &[f64; 7]) -> Ordering {
    a[c].total_cmp(&b[c]).then_with(|| {
        (0..7)
            .map(|j| a[j].total_cmp(&b[j]))
            .find(|o| o.is_ne())
            .unwrap_or(Ordering::Equal)
    })
}

/// A split value strictly above `a` and at most `b` (for `a < b`): the
/// midpoint, or `b` when the midpoint rounds down onto `a`.
fn threshold(a: f64, b: f64) -> f64 {
    let mid = 0.5 * a + 0.5 * b;
    if mid > a {
        mid
    } else {
        b
    }
}

/// Splits `pts` (one tree node at `level`) into equal-count groups, depth
/// first, appending the node's thresholds to its level and the leaves'
/// boxes in cell order.
fn split_level(
    pts: &mut [[f64; 7]],
    level: usize,
    split: &[usize; 3],
    thresholds: &mut [Vec<f64>; 3],
    boxes: &mut Vec<CellBox>,
) {
    if level == 3 {
        boxes.push(CellBox::bounding(pts));
        return;
    }
    let n = split[level];
    let g = pts.len() / n;
    if n > 1 {
        let c = QUANTILE_COORDS[level];
        pts.sort_unstable_by(|a, b| cmp_on(c, a, b));
        for j in 1..n {
            thresholds[level].push(threshold(pts[j * g - 1][c], pts[j * g][c]));
        }
    }
    for group in pts.chunks_mut(g) {
        split_level(group, level + 1, split, thresholds, boxes);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::num::rng::{Purpose, Stream};
    use crate::regress::mesh::quadrant;
    use crate::regress::mesh::test_support::cfg;
    use std::f64::consts::PI;

    const QUICK: [usize; 7] = [2, 2, 3, 2, 2, 3, 1];
    const DEFAULT: [usize; 7] = [2, 2, 4, 2, 2, 4, 2];

    /// A random chi around the mesh (wider than it, to exercise clamping).
    fn random_chi(s: &mut Stream) -> [f64; 7] {
        let mut c = [0.0; 7];
        for j in [0, 1, 3, 4] {
            c[j] = s.uniform_in(-250.0, 250.0);
        }
        c[2] = s.uniform_in(-PI, PI);
        c[5] = s.uniform_in(-PI, PI);
        c[6] = s.uniform_in(3.0, 14.0);
        c
    }

    #[test]
    fn equal_counts_and_assignment() {
        for (cells, m, sym) in [
            (QUICK, 200, Symmetry::Paper),
            (DEFAULT, 40, Symmetry::Paper),
            (DEFAULT, 40, Symmetry::None),
            ([2, 1, 2, 1, 2, 5, 3], 50, Symmetry::None),
            ([1, 1, 1, 1, 1, 1, 1], 60, Symmetry::None),
        ] {
            let c = cfg(cells, m, sym);
            let (mesh, part) = Partition::build(&c).unwrap();
            assert_eq!(mesh.len(), part.n_cells() * m);
            let mut seen = vec![0usize; part.n_cells()];
            for id in 0..part.n_cells() as CellId {
                let r = part.cell_range(id);
                assert_eq!(r.len(), m);
                let b = part.cell_box(id);
                for p in &mesh.points()[r] {
                    assert!(b.contains(p));
                    let got = part.cell_of(p).unwrap();
                    assert_eq!(got, id, "{cells:?} point {p:?}");
                    seen[got as usize] += 1;
                    let (q1, q2) = part.cell_pair(id);
                    assert_eq!(
                        crate::regress::mesh::position_cell(p[0], p[1], cells[0], cells[1]),
                        q1
                    );
                    assert_eq!(
                        crate::regress::mesh::position_cell(p[3], p[4], cells[3], cells[4]),
                        q2
                    );
                }
                // The box is tight: each face is touched by a point.
                for j in 0..7 {
                    let pts = &mesh.points()[part.cell_range(id)];
                    assert!(pts.iter().any(|p| p[j] == b.lo[j]));
                    assert!(pts.iter().any(|p| p[j] == b.hi[j]));
                }
            }
            assert!(seen.iter().all(|&n| n == m));
        }
    }

    #[test]
    fn cell_counts_per_symmetry() {
        for (sym, n) in [
            (Symmetry::Paper, 320),
            (Symmetry::Exact, 256),
            (Symmetry::None, 512),
        ] {
            let (mesh, part) = Partition::build(&cfg(DEFAULT, 3, sym)).unwrap();
            assert_eq!(part.n_cells(), n, "{sym:?}");
            assert_eq!(mesh.len(), n * 3);
        }
        let (_, part) = Partition::build(&cfg(QUICK, 3, Symmetry::Paper)).unwrap();
        assert_eq!(part.n_cells(), 90);
    }

    #[test]
    fn unkept_combinations_have_no_cell() {
        let (_, part) = Partition::build(&cfg(DEFAULT, 3, Symmetry::Paper)).unwrap();
        let mut s = Stream::new(1, Purpose::Test, &[]);
        let kept = crate::regress::mesh::kept_quadrant_pairs(Symmetry::Paper);
        for _ in 0..5000 {
            let chi = random_chi(&mut s);
            let q = (quadrant(chi[0], chi[1]), quadrant(chi[3], chi[4]));
            match part.cell_of(&chi) {
                Some(id) => assert_eq!(part.cell_pair(id), q),
                None => assert!(!kept.contains(&q)),
            }
            assert_eq!(part.cell_of(&chi).is_some(), kept.contains(&q));
        }
        // Exact: the canonical half plane y1 >= 0, including y1 = +-0.
        let (_, part) = Partition::build(&cfg(DEFAULT, 3, Symmetry::Exact)).unwrap();
        assert!(part.cell_of(&[5.0, 0.0, 0.0, 1.0, -1.0, 0.0, 8.0]).is_some());
        assert!(part.cell_of(&[-5.0, -0.0, 0.0, 1.0, -1.0, 0.0, 8.0]).is_some());
        assert!(part.cell_of(&[5.0, -1e-300, 0.0, 1.0, -1.0, 0.0, 8.0]).is_none());
    }

    /// The padded lookup is the run-walking one: on mesh points (every
    /// threshold is met exactly by the point at it), random states, axes,
    /// infinities and NaN; and a split of more than `PAD + 1` groups uses
    /// the runs.
    #[test]
    fn padded_lookup_equals_walking_the_runs() {
        let specials = [0.0, -0.0, f64::INFINITY, f64::NEG_INFINITY, f64::NAN, 1e300];
        for (cells, m, sym) in [
            (QUICK, 60, Symmetry::Paper),
            (DEFAULT, 40, Symmetry::Paper),
            ([2, 2, 4, 2, 2, 4, 1], 30, Symmetry::Paper),
            ([2, 1, 2, 1, 2, 5, 3], 20, Symmetry::None),
            ([2, 2, 7, 2, 2, 2, 1], 20, Symmetry::None),
            ([1, 1, 1, 1, 1, 1, 1], 20, Symmetry::None),
        ] {
            let (mesh, part) = Partition::build(&cfg(cells, m, sym)).unwrap();
            let wide = cells.iter().any(|&n| n > PAD + 1);
            assert_eq!(part.padded.levels.is_none(), wide, "{cells:?}");
            let back = Partition::from_spec(part.spec()).unwrap();
            assert_eq!(back, part);
            let mut s = Stream::new(7, Purpose::Test, &[]);
            let mut states: Vec<[f64; 7]> = mesh.points().to_vec();
            states.extend((0..3000).map(|_| random_chi(&mut s)));
            for j in 0..7 {
                for &v in &specials {
                    let mut c = random_chi(&mut s);
                    c[j] = v;
                    states.push(c);
                }
            }
            for chi in &states {
                assert_eq!(part.cell_of(chi), part.cell_of_by_runs(chi), "{cells:?} {chi:?}");
                assert_eq!(back.cell_of(chi), part.cell_of(chi));
            }
            // The batch lookup (level by level) is the same,
            // with a stale `out` to overwrite.
            let mut out = vec![7u32; 5];
            part.cells_of(&states, &mut out);
            assert_eq!(out.len(), states.len());
            for (chi, &c) in states.iter().zip(&out) {
                assert_eq!(part.cell_of(chi).unwrap_or(NO_CELL), c, "{cells:?} {chi:?}");
            }
        }
    }

    #[test]
    fn lookup_descends_the_quantile_tree() {
        // Cells of one combination are ordered by psir1 group, then psir2, then v.
        // DEFAULT: id = k * 32 + (g2 * 4 + g5) * 2 + g6.
        let (_, part) = Partition::build(&cfg(DEFAULT, 30, Symmetry::Paper)).unwrap();
        let per = part.cells_per_combo();
        assert_eq!(per, 32);
        for k in 0..part.kept_pairs().len() {
            let b = |a: usize| part.cell_box((k * per + a) as CellId);
            for a in 0..per - 1 {
                if a % 2 == 0 {
                    // Same psir1 and psir2 group: v increases.
                    assert!(b(a).hi[6] < b(a + 1).lo[6]);
                } else if (a + 1) % 8 != 0 {
                    // Next psir2 group of the same psir1 group.
                    assert!(b(a).hi[5] < b(a + 1).lo[5]);
                }
                if a + 8 < per {
                    assert!(b(a).hi[2] < b(a + 8).lo[2]);
                }
            }
        }
    }

    #[test]
    fn clamp_is_nearest_point_of_box() {
        let (_, part) = Partition::build(&cfg(QUICK, 100, Symmetry::Paper)).unwrap();
        let mut s = Stream::new(2, Purpose::Test, &[]);
        let dist = |a: &[f64; 7], b: &[f64; 7]| {
            let d: Vec<f64> = (0..7).map(|j| (a[j] - b[j]).abs()).collect();
            let l1 = d.iter().sum::<f64>();
            let l2 = d.iter().map(|x| x * x).sum::<f64>().sqrt();
            let linf = d.iter().cloned().fold(0.0, f64::max);
            [l1, l2, linf]
        };
        for trial in 0..300 {
            let chi = random_chi(&mut s);
            let id = (trial % part.n_cells()) as CellId;
            let b = part.cell_box(id);
            let c = part.clamp(id, &chi);
            assert!(b.contains(&c));
            assert_eq!(part.clamp(id, &c), c, "clamp is idempotent");
            let dc = dist(&chi, &c);
            for i in 0..600 {
                // Uniform over the box, and (every other one) box points near
                // the clamped one, where a wrong answer would show first.
                let q: [f64; 7] = if i % 2 == 0 {
                    std::array::from_fn(|j| s.uniform_in(b.lo[j], b.hi[j]))
                } else {
                    let d: [f64; 7] =
                        std::array::from_fn(|j| (b.hi[j] - b.lo[j]) * s.uniform_in(-0.05, 0.05));
                    b.clamp(&std::array::from_fn(|j| c[j] + d[j]))
                };
                let dq = dist(&chi, &q);
                for (n, (x, y)) in dc.iter().zip(&dq).enumerate() {
                    assert!(x <= &(y + 1e-12), "norm {n}: {x} > {y}");
                }
            }
            // An inside point is unchanged.
            let inside: [f64; 7] = std::array::from_fn(|j| s.uniform_in(b.lo[j], b.hi[j]));
            assert_eq!(part.clamp(id, &inside), inside);
        }
        let b = part.cell_box(0);
        let c = b.clamp(&[f64::NAN; 7]);
        assert!(b.contains(&c));
        // Never panics on NaN.
        let _ = part.cell_of(&[f64::NAN; 7]);
    }

    #[test]
    fn deterministic_build() {
        let c = cfg(QUICK, 60, Symmetry::Paper);
        let (m1, p1) = Partition::build(&c).unwrap();
        let (mut m2, p2) = Partition::build(&c).unwrap();
        assert_eq!(p1, p2);
        let bits = |m: &Mesh| -> Vec<u64> { m.points().iter().flat_map(|p| p.map(f64::to_bits)).collect() };
        assert_eq!(bits(&m1), bits(&m2));
        // Idempotent on an already partitioned mesh.
        let p3 = Partition::new(&c, &mut m2).unwrap();
        assert_eq!(p3, p1);
        assert_eq!(bits(&m1), bits(&m2));
        let mut c2 = c.clone();
        c2.seed += 1;
        let (_, p4) = Partition::build(&c2).unwrap();
        assert_ne!(p4.spec().thresholds, p1.spec().thresholds);
    }

    #[test]
    fn mismatched_mesh_is_rejected() {
        let c = cfg(QUICK, 60, Symmetry::Paper);
        let mut mesh = Mesh::generate(&c).unwrap();
        let mut c2 = c.clone();
        c2.partition.points_per_cell = 61;
        let e = Partition::new(&c2, &mut mesh).unwrap_err().to_string();
        assert!(e.contains("points_per_cell"), "{e}");
        let mut c3 = c.clone();
        c3.regression.symmetry = Symmetry::None;
        let e = Partition::new(&c3, &mut mesh).unwrap_err().to_string();
        assert!(e.contains("symmetry"), "{e}");
    }

    #[test]
    fn spec_round_trip() {
        for (cells, sym) in [
            (DEFAULT, Symmetry::Paper),
            (QUICK, Symmetry::Exact),
            ([2, 1, 3, 1, 1, 1, 2], Symmetry::None),
        ] {
            let (_, part) = Partition::build(&cfg(cells, 40, sym)).unwrap();
            // Through text as a policy file would carry it (TOML writes f64 exactly).
            let text = toml::to_string(&part.spec()).unwrap();
            let spec: PartitionSpec = toml::from_str(&text).unwrap();
            assert_eq!(spec, part.spec());
            let back = Partition::from_spec(spec).unwrap();
            assert_eq!(back, part);
            let mut s = Stream::new(3, Purpose::Test, &[]);
            for _ in 0..10_000 {
                let chi = random_chi(&mut s);
                assert_eq!(back.cell_of(&chi), part.cell_of(&chi));
                assert_eq!(back.locate(&chi), part.locate(&chi));
            }
        }
    }

    #[test]
    fn corrupted_specs_are_rejected() {
        let (_, part) = Partition::build(&cfg(DEFAULT, 20, Symmetry::Paper)).unwrap();
        let good = part.spec();
        let check = |f: &dyn Fn(&mut PartitionSpec), want: &str| {
            let mut s = good.clone();
            f(&mut s);
            let e = Partition::from_spec(s).unwrap_err().to_string();
            assert!(e.contains(want), "expected `{want}` in: {e}");
        };
        check(&|s| s.boxes[7].lo[3] = f64::NAN, "boxes[7]");
        check(&|s| s.boxes[9].hi[2] = f64::INFINITY, "boxes[9]");
        check(&|s| s.boxes[5].lo[6] = s.boxes[5].hi[6] + 1.0, "lo");
        check(
            &|s| s.boxes.pop().map(|_| ()).unwrap_or(()),
            "must hold 320 boxes",
        );
        check(&|s| s.thresholds[0].swap(0, 2), "thresholds[0][");
        check(&|s| s.thresholds[0].swap(0, 2), "non-decreasing");
        check(&|s| s.thresholds[1][3] = f64::NAN, "thresholds[1][3]");
        check(&|s| s.thresholds[2].push(0.0), "thresholds[2]");
        check(&|s| s.kept.pop().map(|_| ()).unwrap_or(()), "kept");
        check(&|s| s.cells[2] = 3, "thresholds[0]");
        check(&|s| s.cells[0] = 3, "cells[0]");
        check(&|s| s.cells[1] = 1, "symmetry");
        check(&|s| s.format = 99, "format");
        check(&|s| s.points_per_cell = 0, "points_per_cell");
        assert!(Partition::from_spec(good).is_ok());
    }

    /// Timings; run with `cargo test --release -p tandem --lib
    /// partition::tests::timing -- --ignored --nocapture`.
    #[test]
    #[ignore]
    fn timing() {
        let c = Config::preset("paper").unwrap();
        let t0 = std::time::Instant::now();
        let mut mesh = Mesh::generate(&c).unwrap();
        let t1 = std::time::Instant::now();
        let part = Partition::new(&c, &mut mesh).unwrap();
        let t2 = std::time::Instant::now();
        println!(
            "paper mesh: {} points, generate {:.2} s, partition {:.2} s",
            mesh.len(),
            (t1 - t0).as_secs_f64(),
            (t2 - t1).as_secs_f64()
        );
        // Canonicalised states, as in the policy loop: every one has a cell.
        let mut s = Stream::new(4, Purpose::Test, &[]);
        let chis: Vec<[f64; 7]> = std::iter::repeat_with(|| random_chi(&mut s))
            .filter(|c| part.cell_of(c).is_some())
            .take(1 << 12)
            .collect();
        let reps = 1000;
        let t = std::time::Instant::now();
        let mut acc = 0u64;
        for _ in 0..reps {
            for chi in &chis {
                acc = acc.wrapping_add(part.cell_of(std::hint::black_box(chi)).unwrap_or(0) as u64);
            }
        }
        let ns = t.elapsed().as_secs_f64() * 1e9 / (reps * chis.len()) as f64;
        let t = std::time::Instant::now();
        let mut accf = 0.0;
        for _ in 0..reps {
            for chi in &chis {
                if let Some((_, c)) = part.locate(std::hint::black_box(chi)) {
                    accf += c[0];
                }
            }
        }
        let ns2 = t.elapsed().as_secs_f64() * 1e9 / (reps * chis.len()) as f64;
        println!("cell_of {ns:.1} ns, locate {ns2:.1} ns ({acc} {accf})");
    }
}
