//! The stochastic mesh of SPEC 6: `M` continuous states `chi = (x1, y1,
//! psir1, x2, y2, psir2, v)`, generated per quadrant combination so that
//! every kept cell of the partition gets exactly `m` points.
//!
//! Position cells. A UAV's position cell is set by the signs of its
//! coordinates along the axes with `L = 2` (see [`position_cell`]); zero
//! (of either sign) counts as positive. With both axes split it is the
//! standard quadrant (see [`quadrant`]). A *quadrant combination* is the
//! pair `(cell of UAV 1, cell of UAV 2)`; its *combination index* is
//! `(c1 - 1) * n2 + (c2 - 1)` with `n2` the number of position cells of
//! UAV 2, the same under every symmetry mode.
//!
//! Streams. Point `i` of combination `c` is drawn from
//! `StreamKey::new(seed, Purpose::Mesh, &[c]).stream(i)`, so a combination's
//! points do not depend on which other combinations are kept, on the order
//! of generation or on threads. Draw order per point: UAV 1 (radius by
//! rejection, angle by rejection, heading), UAV 2 (same), speed.

use crate::model::config::{Config, Symmetry};
use crate::num::rng::{Purpose, Stream, StreamKey};
use crate::num::trig::sin_cos;
use crate::num::trig::wrap_angle;
use std::f64::consts::{FRAC_PI_2, PI, TAU};
use std::ops::Range;

/// Coordinates of `chi` that hold planar positions (split by sign).
pub const POSITION_COORDS: [usize; 4] = [0, 1, 3, 4];
/// Coordinates of `chi` split into equal-count quantile cells, in tree order.
pub const QUANTILE_COORDS: [usize; 3] = [2, 5, 6];

/// A mesh that cannot be generated from a configuration.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum MeshError {
    #[error("config field `{field}`: {rule}")]
    Invalid { field: String, rule: String },
}

fn invalid(field: &str, rule: impl Into<String>) -> MeshError {
    MeshError::Invalid {
        field: field.to_string(),
        rule: rule.into(),
    }
}

/// Standard quadrant of `(x, y)`: 1: x>0,y>0; 2: x<0,y>0; 3: x<0,y<0;
/// 4: x>0,y<0. A zero coordinate (+0 or -0) counts as positive, so the axes
/// belong to quadrants 1 (`y = 0, x >= 0`), 2 (`x < 0, y = 0`) and 1/4
/// (`x = 0`); NaN also counts as positive. Reflection `y -> -y` maps 1<->4,
/// 2<->3 for every point off the x-axis.
#[inline(always)]
pub fn quadrant(x: f64, y: f64) -> u8 {
    QUADRANT[(x < 0.0) as usize][(y < 0.0) as usize]
}

/// `QUADRANT[x negative][y negative]`.
const QUADRANT: [[u8; 2]; 2] = [[1, 4], [2, 3]];

/// Number of position cells of one UAV with `lx`, `ly` cells along x, y.
#[inline]
pub fn position_cells(lx: usize, ly: usize) -> usize {
    lx * ly
}

/// Position cell (1-based) of `(x, y)` for a UAV with `lx`, `ly` in {1, 2}
/// cells along x and y: both 2: [`quadrant`]; only x split: 1 for x >= 0,
/// 2 for x < 0; only y split: 1 for y >= 0, 2 for y < 0; none: 1. Same
/// boundary convention as [`quadrant`].
#[inline(always)]
pub fn position_cell(x: f64, y: f64, lx: usize, ly: usize) -> u8 {
    let nx = (x < 0.0) as usize;
    let ny = (y < 0.0) as usize;
    match (lx, ly) {
        (2, 2) => QUADRANT[nx][ny],
        (2, _) => 1 + nx as u8,
        (_, 2) => 1 + ny as u8,
        _ => 1,
    }
}

/// Kept quadrant pairs `(q1, q2)` when all four position coordinates are
/// split (L = 2), in lexicographic order:
/// - `None`: all 16;
/// - `Paper`: all but (3,3), (4,4), (4,3), (3,4), (2,4), (4,2) (10 kept):
///   one representative per orbit of `(q1, q2) -> (R q2, R q1)`;
/// - `Exact`: UAV 1 in the upper half plane, `q1 ∈ {1, 2}` (8 kept): the
///   reflection `(q1, q2) -> (R q1, R q2)` pairs each with one that has
///   `q1 ∈ {3, 4}`.
pub fn kept_quadrant_pairs(mode: Symmetry) -> Vec<(u8, u8)> {
    const PAPER_DROPPED: [(u8, u8); 6] = [(3, 3), (4, 4), (4, 3), (3, 4), (2, 4), (4, 2)];
    let all = (1..=4u8).flat_map(|a| (1..=4u8).map(move |b| (a, b)));
    match mode {
        Symmetry::None => all.collect(),
        Symmetry::Paper => all.filter(|p| !PAPER_DROPPED.contains(p)).collect(),
        Symmetry::Exact => all.filter(|&(a, _)| a <= 2).collect(),
    }
}

/// Kept position-cell pairs for partition cell counts `cells` (L) and a
/// symmetry mode, in lexicographic order. Symmetry reductions act on
/// quadrants, so `Paper` and `Exact` need L = 2 on x1, y1, x2, y2.
pub fn kept_pairs(cells: &[usize; 7], mode: Symmetry) -> Result<Vec<(u8, u8)>, MeshError> {
    check_cells(cells)?;
    if mode == Symmetry::None {
        let n1 = position_cells(cells[0], cells[1]) as u8;
        let n2 = position_cells(cells[3], cells[4]) as u8;
        return Ok((1..=n1).flat_map(|a| (1..=n2).map(move |b| (a, b))).collect());
    }
    if let Some(&i) = POSITION_COORDS.iter().find(|&&i| cells[i] != 2) {
        return Err(invalid(
            "regression.symmetry",
            format!(
                "`{}` needs partition.cells = 2 for x1, y1, x2, y2 (quadrant splits), but partition.cells[{i}] = {}; use `none`",
                symmetry_name(mode),
                cells[i]
            ),
        ));
    }
    Ok(kept_quadrant_pairs(mode))
}

pub(crate) fn symmetry_name(mode: Symmetry) -> &'static str {
    match mode {
        Symmetry::Paper => "paper",
        Symmetry::Exact => "exact",
        Symmetry::None => "none",
    }
}

/// Combination index of the position-cell pair `(c1, c2)` (1-based cells):
/// `(c1 - 1) * n2 + (c2 - 1)`. It keys the pair's mesh stream.
#[inline]
pub fn combo_index(cells: &[usize; 7], c1: u8, c2: u8) -> usize {
    (c1 as usize - 1) * position_cells(cells[3], cells[4]) + (c2 as usize - 1)
}

/// The partition cell counts are usable: every L >= 1, positions in {1, 2}.
pub(crate) fn check_cells(cells: &[usize; 7]) -> Result<(), MeshError> {
    for (i, &l) in cells.iter().enumerate() {
        if l == 0 {
            return Err(invalid(&format!("partition.cells[{i}]"), "must be at least 1"));
        }
        if POSITION_COORDS.contains(&i) && l > 2 {
            return Err(invalid(
                &format!("partition.cells[{i}]"),
                format!("position coordinates are split by sign: 1 or 2 cells, got {l}"),
            ));
        }
    }
    Ok(())
}

/// Cells per quadrant combination: the product of L over psir1, psir2, v.
pub(crate) fn cells_per_combo(cells: &[usize; 7]) -> Option<usize> {
    QUANTILE_COORDS
        .iter()
        .try_fold(1usize, |acc, &i| acc.checked_mul(cells[i]))
}

/// Standard normal CDF.
fn phi(z: f64) -> f64 {
    0.5 * (1.0 + libm::erf(z / std::f64::consts::SQRT_2))
}

/// The sampling parameters of one mesh, validated.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Sampler {
    rho_mean: f64,
    rho_std: f64,
    rho_max: f64,
    v_min: f64,
    v_max: f64,
    /// Position split counts (lx, ly) per UAV.
    pos: [(usize, usize); 2],
}

impl Sampler {
    fn new(cfg: &Config) -> Result<Self, MeshError> {
        let m = &cfg.mesh;
        let pos_finite = |f: &str, x: f64| {
            if x.is_finite() && x > 0.0 {
                Ok(())
            } else {
                Err(invalid(f, format!("must be positive and finite, got {x}")))
            }
        };
        pos_finite("mesh.rho_mean", m.rho_mean)?;
        pos_finite("mesh.rho_std", m.rho_std)?;
        pos_finite("mesh.truncation", m.truncation)?;
        // Rejection sampling needs a reasonable acceptance rate, or it spins.
        let accept = phi(m.truncation) - phi(-m.rho_mean / m.rho_std);
        if accept.is_nan() || accept < 0.01 {
            return Err(invalid(
                "mesh.truncation",
                format!("radius window (0, mu + t sigma] keeps only {accept:e} of N(mu, sigma^2); need at least 1%"),
            ));
        }
        let t = &cfg.target;
        if !(t.v_min.is_finite() && t.v_max.is_finite() && t.v_min <= t.v_max) {
            return Err(invalid(
                "target.v_min",
                format!("need finite v_min <= v_max, got [{}, {}]", t.v_min, t.v_max),
            ));
        }
        let c = &cfg.partition.cells;
        check_cells(c)?;
        Ok(Sampler {
            rho_mean: m.rho_mean,
            rho_std: m.rho_std,
            rho_max: m.rho_mean + m.truncation * m.rho_std,
            v_min: t.v_min,
            v_max: t.v_max,
            pos: [(c[0], c[1]), (c[3], c[4])],
        })
    }

    /// Radius ~ N(mu, sigma^2) restricted to (0, mu + t sigma], by rejection.
    fn radius(&self, s: &mut Stream) -> f64 {
        loop {
            let r = self.rho_mean + self.rho_std * s.normal();
            if r > 0.0 && r <= self.rho_max {
                return r;
            }
        }
    }

    /// Position in position cell `cell` (1-based) of a UAV with splits
    /// `(lx, ly)`: radius, then an angle uniform over the cell's angular
    /// range. The point is built in the open first quadrant / half plane and
    /// signs are applied after, so the sign splits hold exactly; a draw
    /// that rounds onto an axis is redrawn.
    fn position(&self, s: &mut Stream, (lx, ly): (usize, usize), cell: u8) -> (f64, f64) {
        let rho = self.radius(s);
        loop {
            let u = open_uniform(s);
            match (lx, ly) {
                (2, 2) => {
                    let (sn, cs) = sin_cos(u * FRAC_PI_2);
                    let (a, b) = (rho * cs, rho * sn);
                    if a > 0.0 && b > 0.0 {
                        return match cell {
                            1 => (a, b),
                            2 => (-a, b),
                            3 => (-a, -b),
                            _ => (a, -b),
                        };
                    }
                }
                (2, _) => {
                    // Angle from the +y axis in (0, pi): x = rho sin t > 0.
                    let (sn, cs) = sin_cos(u * PI);
                    let (a, b) = (rho * sn, rho * cs);
                    if a > 0.0 {
                        return if cell == 1 { (a, b) } else { (-a, b) };
                    }
                }
                (_, 2) => {
                    let (sn, cs) = sin_cos(u * PI);
                    let (a, b) = (rho * cs, rho * sn);
                    if b > 0.0 {
                        return if cell == 1 { (a, b) } else { (a, -b) };
                    }
                }
                _ => {
                    let (sn, cs) = sin_cos(u * TAU);
                    return (rho * cs, rho * sn);
                }
            }
        }
    }

    /// Mesh point `i` of position-cell pair `(c1, c2)` from its own stream.
    fn point(&self, key: &StreamKey, i: u64, (c1, c2): (u8, u8)) -> [f64; 7] {
        let mut s = key.stream(i);
        let (x1, y1) = self.position(&mut s, self.pos[0], c1);
        let h1 = heading(&mut s);
        let (x2, y2) = self.position(&mut s, self.pos[1], c2);
        let h2 = heading(&mut s);
        let v = s.uniform_in(self.v_min, self.v_max);
        [x1, y1, h1, x2, y2, h2, v]
    }
}

/// Uniform on the open interval (0, 1): 53 random bits, offset by half a step.
#[inline]
fn open_uniform(s: &mut Stream) -> f64 {
    ((s.next_u64() >> 11) as f64 + 0.5) * (1.0 / (1u64 << 53) as f64)
}

/// Relative heading uniform on [-pi, pi); the wrap guards the rounding of
/// the top end onto pi.
#[inline]
fn heading(s: &mut Stream) -> f64 {
    wrap_angle(s.uniform_in(-PI, PI))
}

/// The stochastic mesh: points grouped by kept quadrant combination (in the
/// order of [`Mesh::kept_pairs`]), each combination holding
/// [`Mesh::points_per_combo`] points. Within a combination the order is the
/// generation order until [`crate::regress::partition::Partition::new`] sorts it into
/// the partition's tree order.
#[derive(Debug, Clone, PartialEq)]
pub struct Mesh {
    points: Vec<[f64; 7]>,
    cells: [usize; 7],
    points_per_cell: usize,
    points_per_combo: usize,
    symmetry: Symmetry,
    seed: u64,
    kept: Vec<(u8, u8)>,
}

impl Mesh {
    /// Generates the mesh of a configuration (SPEC 6, "Mesh"): for every
    /// kept quadrant combination, `m * L_psir1 * L_psir2 * L_v` points.
    pub fn generate(cfg: &Config) -> Result<Self, MeshError> {
        let sampler = Sampler::new(cfg)?;
        let cells = cfg.partition.cells;
        let m = cfg.partition.points_per_cell;
        if m == 0 {
            return Err(invalid("partition.points_per_cell", "must be at least 1"));
        }
        let kept = kept_pairs(&cells, cfg.regression.symmetry)?;
        let too_big = || {
            invalid(
                "partition.points_per_cell",
                format!("mesh size m * cells overflows (m = {m}, cells = {cells:?})"),
            )
        };
        let per_combo = cells_per_combo(&cells)
            .and_then(|c| c.checked_mul(m))
            .ok_or_else(too_big)?;
        let total = per_combo.checked_mul(kept.len()).ok_or_else(too_big)?;
        // Cell ids are u32 and cell-local point indices must fit u64 streams.
        let n_cells = total / m;
        if u32::try_from(n_cells).is_err() {
            return Err(too_big());
        }
        let mut points = Vec::new();
        points.try_reserve_exact(total).map_err(|_| {
            invalid(
                "partition.points_per_cell",
                format!("cannot allocate {total} mesh points"),
            )
        })?;
        for &(c1, c2) in &kept {
            let key = StreamKey::new(cfg.seed, Purpose::Mesh, &[combo_index(&cells, c1, c2) as u64]);
            points.extend((0..per_combo as u64).map(|i| sampler.point(&key, i, (c1, c2))));
        }
        Ok(Mesh {
            points,
            cells,
            points_per_cell: m,
            points_per_combo: per_combo,
            symmetry: cfg.regression.symmetry,
            seed: cfg.seed,
            kept,
        })
    }

    /// All points, `M` of them, grouped by kept combination.
    #[inline]
    pub fn points(&self) -> &[[f64; 7]] {
        &self.points
    }

    /// Mutable access for in-place reordering by the partition (crate only,
    /// so a mesh's point set cannot change after generation).
    pub(crate) fn points_mut(&mut self) -> &mut [[f64; 7]] {
        &mut self.points
    }

    /// `M`.
    #[inline]
    pub fn len(&self) -> usize {
        self.points.len()
    }

    #[inline]
    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }

    /// Partition cell counts L the mesh was generated for.
    pub fn cells(&self) -> &[usize; 7] {
        &self.cells
    }

    /// `m`.
    pub fn points_per_cell(&self) -> usize {
        self.points_per_cell
    }

    /// Points of each quadrant combination.
    pub fn points_per_combo(&self) -> usize {
        self.points_per_combo
    }

    pub fn symmetry(&self) -> Symmetry {
        self.symmetry
    }

    pub fn seed(&self) -> u64 {
        self.seed
    }

    /// Kept position-cell pairs, in storage order.
    pub fn kept_pairs(&self) -> &[(u8, u8)] {
        &self.kept
    }

    /// Index range in [`Mesh::points`] of kept combination `k` (position in
    /// [`Mesh::kept_pairs`]). Panics if `k` is out of range.
    pub fn combo_range(&self, k: usize) -> Range<usize> {
        assert!(k < self.kept.len(), "combination {k} of {}", self.kept.len());
        k * self.points_per_combo..(k + 1) * self.points_per_combo
    }
}

#[cfg(test)]
pub(crate) mod test_support {
    use super::*;

    /// The paper preset with another partition and symmetry (tests).
    pub fn cfg(cells: [usize; 7], m: usize, sym: Symmetry) -> Config {
        let mut c = Config::preset("paper").expect("paper preset");
        c.partition.cells = cells;
        c.partition.points_per_cell = m;
        c.regression.symmetry = sym;
        c
    }
}

#[cfg(test)]
mod tests {
    use super::test_support::cfg;
    use super::*;

    /// Mean of N(mu, sigma^2) truncated to (a, b].
    fn truncated_normal_mean(mu: f64, sigma: f64, a: f64, b: f64) -> f64 {
        let pdf = |z: f64| (-0.5 * z * z).exp() / (2.0 * PI).sqrt();
        let (za, zb) = ((a - mu) / sigma, (b - mu) / sigma);
        mu + sigma * (pdf(za) - pdf(zb)) / (phi(zb) - phi(za))
    }

    fn truncated_normal_var(mu: f64, sigma: f64, a: f64, b: f64) -> f64 {
        let pdf = |z: f64| (-0.5 * z * z).exp() / (2.0 * PI).sqrt();
        let (za, zb) = ((a - mu) / sigma, (b - mu) / sigma);
        let z = phi(zb) - phi(za);
        let r = (pdf(za) - pdf(zb)) / z;
        sigma * sigma * (1.0 + (za * pdf(za) - zb * pdf(zb)) / z - r * r)
    }

    #[test]
    fn quadrant_numbering_and_boundaries() {
        assert_eq!(quadrant(1.0, 1.0), 1);
        assert_eq!(quadrant(-1.0, 1.0), 2);
        assert_eq!(quadrant(-1.0, -1.0), 3);
        assert_eq!(quadrant(1.0, -1.0), 4);
        assert_eq!(quadrant(0.0, 0.0), 1);
        assert_eq!(quadrant(-0.0, -0.0), 1);
        assert_eq!(quadrant(-1.0, 0.0), 2);
        assert_eq!(quadrant(0.0, -1.0), 4);
        // Reflection y -> -y swaps 1<->4 and 2<->3 off the axis.
        for (x, y) in [(1.0, 2.0), (-1.0, 2.0), (-1.0, -2.0), (1.0, -2.0)] {
            let r = match quadrant(x, y) {
                1 => 4,
                2 => 3,
                3 => 2,
                _ => 1,
            };
            assert_eq!(quadrant(x, -y), r);
        }
        assert_eq!(position_cell(-1.0, 5.0, 2, 1), 2);
        assert_eq!(position_cell(1.0, -5.0, 2, 1), 1);
        assert_eq!(position_cell(-1.0, -5.0, 1, 2), 2);
        assert_eq!(position_cell(-1.0, -5.0, 1, 1), 1);
    }

    #[test]
    fn kept_pair_counts_and_orbits() {
        assert_eq!(kept_quadrant_pairs(Symmetry::None).len(), 16);
        assert_eq!(kept_quadrant_pairs(Symmetry::Exact).len(), 8);
        let paper = kept_quadrant_pairs(Symmetry::Paper);
        assert_eq!(paper.len(), 10);
        let r = |q: u8| 5 - q; // 1<->4, 2<->3
                               // Paper: every pair's orbit under (q1,q2) -> (R q2, R q1) has exactly one kept member.
        for (a, b) in kept_quadrant_pairs(Symmetry::None) {
            let img = (r(b), r(a));
            let n = [(a, b), img].iter().filter(|p| paper.contains(p)).count();
            assert_eq!(n, if img == (a, b) { 2 } else { 1 }, "{a},{b}");
        }
        let exact = kept_quadrant_pairs(Symmetry::Exact);
        for (a, b) in kept_quadrant_pairs(Symmetry::None) {
            let n = [(a, b), (r(a), r(b))]
                .iter()
                .filter(|p| exact.contains(p))
                .count();
            assert_eq!(n, 1);
        }
        let c = [2, 1, 4, 2, 2, 4, 2];
        assert_eq!(kept_pairs(&c, Symmetry::None).unwrap().len(), 8);
        let e = kept_pairs(&c, Symmetry::Paper).unwrap_err().to_string();
        assert!(e.contains("regression.symmetry") && e.contains("cells[1]"), "{e}");
        let e = kept_pairs(&[2, 2, 0, 2, 2, 4, 2], Symmetry::None)
            .unwrap_err()
            .to_string();
        assert!(e.contains("partition.cells[2]"), "{e}");
        let e = kept_pairs(&[2, 3, 1, 2, 2, 4, 2], Symmetry::None)
            .unwrap_err()
            .to_string();
        assert!(e.contains("partition.cells[1]"), "{e}");
    }

    #[test]
    fn sizes_per_symmetry() {
        let l = [2, 2, 4, 2, 2, 4, 2];
        for (sym, cells) in [
            (Symmetry::Paper, 320),
            (Symmetry::Exact, 256),
            (Symmetry::None, 512),
        ] {
            let mesh = Mesh::generate(&cfg(l, 5, sym)).unwrap();
            assert_eq!(mesh.len(), cells * 5, "{sym:?}");
            assert_eq!(mesh.points_per_combo(), 32 * 5);
        }
        let mesh = Mesh::generate(&cfg([2, 2, 3, 2, 2, 3, 1], 7, Symmetry::Paper)).unwrap();
        assert_eq!(mesh.len(), 10 * 9 * 7);
    }

    #[test]
    fn points_respect_their_combination() {
        for l in [
            [2, 2, 3, 2, 2, 3, 1],
            [2, 1, 1, 1, 2, 2, 1],
            [1, 1, 2, 1, 1, 1, 1],
        ] {
            let sym = if l[1] == 2 && l[3] == 2 {
                Symmetry::Paper
            } else {
                Symmetry::None
            };
            let mesh = Mesh::generate(&cfg(l, 50, sym)).unwrap();
            for (k, &(c1, c2)) in mesh.kept_pairs().iter().enumerate() {
                for p in &mesh.points()[mesh.combo_range(k)] {
                    assert_eq!(position_cell(p[0], p[1], l[0], l[1]), c1);
                    assert_eq!(position_cell(p[3], p[4], l[3], l[4]), c2);
                    for j in [0, 1, 3, 4] {
                        if l[j] == 2 {
                            assert_ne!(p[j], 0.0, "sign splits are strict");
                        }
                    }
                }
            }
        }
    }

    #[test]
    fn marginals() {
        let c = cfg([1, 1, 1, 1, 1, 1, 1], 200_000, Symmetry::None);
        let mesh = Mesh::generate(&c).unwrap();
        let n = mesh.len() as f64;
        let (mu, sd) = (c.mesh.rho_mean, c.mesh.rho_std);
        let hi = mu + c.mesh.truncation * sd;
        let tm = truncated_normal_mean(mu, sd, 0.0, hi);
        let tv = truncated_normal_var(mu, sd, 0.0, hi);
        for j in [0usize, 3] {
            let r: Vec<f64> = mesh.points().iter().map(|p| p[j].hypot(p[j + 1])).collect();
            // hypot may round the radius up by an ulp past the bound.
            assert!(r.iter().all(|&r| r > 0.0 && r <= hi * (1.0 + 1e-12)));
            let mean = r.iter().sum::<f64>() / n;
            assert!(
                (mean - tm).abs() < 5.0 * (tv / n).sqrt(),
                "radius mean {mean} vs {tm}"
            );
            // Angles uniform: E[x] = E[y] = 0 with sd E[r^2]/2 per coordinate.
            let s2 = (tv + tm * tm) / 2.0;
            for k in [j, j + 1] {
                let m = mesh.points().iter().map(|p| p[k]).sum::<f64>() / n;
                assert!(m.abs() < 5.0 * (s2 / n).sqrt(), "coord {k} mean {m}");
            }
        }
        for j in [2usize, 5] {
            assert!(mesh.points().iter().all(|p| (-PI..PI).contains(&p[j])));
            let m = mesh.points().iter().map(|p| p[j]).sum::<f64>() / n;
            assert!(m.abs() < 5.0 * (PI * PI / 3.0 / n).sqrt(), "heading mean {m}");
        }
        let (a, b) = (c.target.v_min, c.target.v_max);
        assert!(mesh.points().iter().all(|p| (a..=b).contains(&p[6])));
        let m = mesh.points().iter().map(|p| p[6]).sum::<f64>() / n;
        let se = ((b - a) * (b - a) / 12.0 / n).sqrt();
        assert!((m - 0.5 * (a + b)).abs() < 5.0 * se, "v mean {m}");
    }

    #[test]
    fn quadrant_angles_are_uniform() {
        // Within quadrant 1 the angle is uniform on (0, pi/2): mean pi/4.
        let mesh = Mesh::generate(&cfg([2, 2, 1, 2, 2, 1, 1], 20_000, Symmetry::Exact)).unwrap();
        let pts = &mesh.points()[mesh.combo_range(0)];
        let n = pts.len() as f64;
        let m = pts.iter().map(|p| p[1].atan2(p[0])).sum::<f64>() / n;
        let sd = FRAC_PI_2 / 12f64.sqrt();
        assert!((m - PI / 4.0).abs() < 5.0 * sd / n.sqrt(), "{m}");
    }

    #[test]
    fn deterministic_and_seeded() {
        let c = cfg([2, 2, 3, 2, 2, 3, 1], 40, Symmetry::Paper);
        let a = Mesh::generate(&c).unwrap();
        let b = Mesh::generate(&c).unwrap();
        let bits = |m: &Mesh| -> Vec<u64> { m.points().iter().flat_map(|p| p.map(f64::to_bits)).collect() };
        assert_eq!(bits(&a), bits(&b));
        let mut c2 = c.clone();
        c2.seed ^= 1;
        let d = Mesh::generate(&c2).unwrap();
        assert_eq!(a.len(), d.len());
        assert!(a.points().iter().zip(d.points()).all(|(p, q)| p != q));
        // A combination's points do not depend on the symmetry mode.
        let mut c3 = c.clone();
        c3.regression.symmetry = Symmetry::None;
        let e = Mesh::generate(&c3).unwrap();
        for (k, pair) in a.kept_pairs().iter().enumerate() {
            let ke = e.kept_pairs().iter().position(|p| p == pair).unwrap();
            assert_eq!(a.points()[a.combo_range(k)], e.points()[e.combo_range(ke)]);
        }
    }

    #[test]
    fn rejects_bad_configs() {
        let mut c = cfg([2, 2, 4, 2, 2, 4, 2], 10, Symmetry::Paper);
        c.mesh.rho_std = f64::NAN;
        assert!(Mesh::generate(&c)
            .unwrap_err()
            .to_string()
            .contains("mesh.rho_std"));
        let mut c = cfg([2, 2, 4, 2, 2, 4, 2], 10, Symmetry::Paper);
        c.mesh.rho_mean = 1.0;
        c.mesh.rho_std = 100.0;
        c.mesh.truncation = 1e-6;
        assert!(Mesh::generate(&c)
            .unwrap_err()
            .to_string()
            .contains("mesh.truncation"));
        let c = cfg([2, 2, 4, 1, 2, 4, 2], 10, Symmetry::Exact);
        assert!(Mesh::generate(&c)
            .unwrap_err()
            .to_string()
            .contains("regression.symmetry"));
        let c = cfg([2, 2, 4, 2, 2, 4, 2], 0, Symmetry::Exact);
        assert!(Mesh::generate(&c)
            .unwrap_err()
            .to_string()
            .contains("points_per_cell"));
        let c = cfg([2, 2, usize::MAX, 2, 2, 4, 2], 10, Symmetry::Exact);
        assert!(Mesh::generate(&c).unwrap_err().to_string().contains("overflows"));
    }
}
