//! Evaluating any `Q_k`: canonicalise, locate the cell, clamp, evaluate
//! the quadratic in slot lanes and take the argmin, one state at a time or
//! a whole batch grouped by block (AVX2 and portable builds, same bits),
//! plus the domain check. The hot path of training and of the controller,
//! apart from how policies are stored.

use super::schema::PolicyError;
use super::slots::{allowed_slots, argmin_allowed, argmin_allowed4, mac4_allowed, slot_action, ACTION_SLOTS};
use super::step_q::StepQ;
use crate::decoupled::{DecoupledValues, N_FEATURES};
use crate::model::config::Config;
use crate::model::kernel::StateBatch;
use crate::model::roll::RollSet;
use crate::model::state::{JointAction, RollPair, State, UavRel};
use crate::regress::basis::{quadratic_basis_lanes, N_BASIS, N_CHI};
use crate::regress::partition::{Partition, PartitionSpec, NO_CELL};
use crate::regress::symmetry::{Symmetries, SymmetryMap};
use std::sync::Arc;

/// What evaluating any `Q_k` needs: the partition, the symmetries, the rolls.
#[derive(Debug, Clone)]
pub struct QEvaluator {
    pub rolls: RollSet,
    pub sym: Symmetries,
    pub partition: Partition,
    /// The decoupled-value tables of a job or policy with features (SPEC
    /// 6.1); `Q_k` with 38 terms per action reads step `k`'s.
    pub decoupled: Option<Arc<DecoupledValues>>,
}

impl QEvaluator {
    pub fn new(cfg: &Config, spec: &PartitionSpec) -> Result<Self, PolicyError> {
        Self::from_parts(&cfg.uav.roll_set_deg, cfg.regression.symmetry, spec)
    }

    pub(super) fn from_parts(
        roll_deg: &[f64],
        mode: crate::model::config::Symmetry,
        spec: &PartitionSpec,
    ) -> Result<Self, PolicyError> {
        let rolls = RollSet::new(roll_deg);
        let partition =
            Partition::from_spec(spec.clone()).map_err(|e| PolicyError::Invalid(e.to_string()))?;
        Ok(QEvaluator {
            sym: Symmetries::new(mode, &rolls),
            rolls,
            partition,
            decoupled: None,
        })
    }

    /// The evaluator with decoupled-value tables.
    pub fn with_decoupled(mut self, d: Option<Arc<DecoupledValues>>) -> Self {
        self.decoupled = d;
        self
    }

    pub fn with_partition(cfg: &Config, partition: Partition) -> Self {
        let rolls = RollSet::from_config(cfg);
        QEvaluator {
            sym: Symmetries::new(cfg.regression.symmetry, &rolls),
            rolls,
            partition,
            decoupled: None,
        }
    }

    /// [`Self::decide`] for every state of a batch (the training hot loop),
    /// compiled for AVX2 where the CPU has it; same bits either way (Rust
    /// never fuses multiply-adds on its own).
    pub fn decide_all(&self, q: &StepQ, batch: &StateBatch, out: &mut [JointAction]) {
        dispatch_avx2!(
            self.decide_all_avx2(q, batch, out),
            self.decide_all_portable(q, batch, out)
        )
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    unsafe fn decide_all_avx2(&self, q: &StepQ, batch: &StateBatch, out: &mut [JointAction]) {
        self.decide_all_portable(q, batch, out)
    }

    /// Evaluates the states grouped by Q block: a task's states cluster in
    /// a few (roll pair, cell) blocks, so grouping turns most 2.6 KB block
    /// fetches into cache hits. The grouping is a counting sort (linear; a
    /// comparison sort of the keys was 4% of a training run) into
    /// per-thread scratch, so a call allocates nothing. The states are
    /// located in passes (canonical forms, then the partition level by
    /// level, see [`Partition::cells_of`]), and a group of four
    /// clamps into its one cell's box as it is evaluated. Each state's
    /// arithmetic is unchanged, so the decisions are exactly those of
    /// [`Self::decide`].
    #[inline(always)]
    pub(super) fn decide_all_portable(&self, q: &StepQ, batch: &StateBatch, out: &mut [JointAction]) {
        let n = out.len().min(batch.len());
        let fk = self.feature_step(q);
        // Once per batch: the term count is a division, the loop per state.
        let nt = q.n_terms();
        // Taken out of the thread-local rather than used inside `with`: a
        // closure there is compiled without this function's AVX2 (measured
        // 20% slower decisions).
        let mut scratch = DECIDE_SCRATCH.take();
        {
            let sc = &mut scratch;
            // Sized first and written by index. Not cleared first: every
            // entry is written below, and clearing made each resize a
            // memset of the whole batch.
            sc.chi.resize(n, [0.0; N_CHI]);
            sc.maps.resize(n, SymmetryMap::Identity);
            sc.rps.resize(n, RollPair([0, 0]));
            sc.rpi.resize(n, NO_CELL);
            {
                let chi = &mut sc.chi[..n];
                let (maps, rps, rpi) = (&mut sc.maps[..n], &mut sc.rps[..n], &mut sc.rpi[..n]);
                for i in 0..n {
                    let (c, map) = self.sym.canonicalize(&batch.get(i));
                    chi[i] = c.chi();
                    let rp = c.roll_pair();
                    maps[i] = map;
                    rps[i] = rp;
                    rpi[i] = self.sym.roll_pair_index(rp).map_or(NO_CELL, |r| r as u32);
                }
            }
            self.partition.cells_of(&sc.chi[..n], &mut sc.cells);
            // Blocks, then one bucket for states outside the tables.
            // Canonical states always have a kept roll pair and a kept cell.
            let outside = (q.n_roll_pairs * q.n_cells) as u32;
            let n_cells = self.partition.n_cells();
            sc.keys.clear();
            sc.keys.extend(sc.rpi.iter().zip(&sc.cells).map(|(&r, &c)| {
                if r == NO_CELL || c == NO_CELL {
                    outside
                } else {
                    (r as usize * n_cells + c as usize).min(outside as usize) as u32
                }
            }));
            sc.feat.clear();
            if let (Some(k), Some(d)) = (fk, &self.decoupled) {
                for i in 0..n {
                    let mut feat = [[0.0; 3]; N_FEATURES];
                    if sc.keys[i] != outside {
                        let (rp, map, x) = (sc.rps[i], sc.maps[i], &sc.chi[i]);
                        for (j, f) in feat.iter_mut().enumerate() {
                            let u = UavRel {
                                x: x[3 * j],
                                y: x[3 * j + 1],
                                psi: x[3 * j + 2],
                                roll: rp.0[j],
                            };
                            *f = Self::feature(d, k, map, j, &u, x[6]);
                        }
                    }
                    sc.feat.push(feat);
                }
            }
            // Counting sort over the blocks the batch touches (the
            // evaluation order does not change any state's bits): zeroing
            // and prefix-summing every block's counter (2,400 on quick,
            // 4,800 on paper) in each call was 3% of the decisions.
            // `count` is all zeros between calls.
            sc.count.resize(sc.count.len().max(outside as usize + 1), 0);
            sc.touched.clear();
            for &k in &sc.keys {
                let c = &mut sc.count[k as usize];
                if *c == 0 {
                    sc.touched.push(k);
                }
                *c += 1;
            }
            // In block order: coefficient blocks in address order ran 5%
            // faster than in order of first appearance.
            sc.touched.sort_unstable();
            let mut offset = 0;
            for &k in &sc.touched {
                let c = &mut sc.count[k as usize];
                (*c, offset) = (offset, offset + *c);
            }
            // Every entry is written (a permutation of 0..n).
            sc.order.resize(n, 0);
            for (i, &k) in sc.keys.iter().enumerate() {
                let p = &mut sc.count[k as usize];
                sc.order[*p as usize] = i as u32;
                *p += 1;
            }
            // After the scatter each counter is its run's end.
            sc.ends.clear();
            for &k in &sc.touched {
                sc.ends.push(sc.count[k as usize]);
                sc.count[k as usize] = 0;
            }
            const NO_FEAT: [[f64; 3]; N_FEATURES] = [[0.0; 3]; N_FEATURES];
            let feat = |i: usize| sc.feat.get(i).unwrap_or(&NO_FEAT);
            // Runs of one block, four states at a time: one state's nine
            // sums are a chain of 36 dependent adds (latency-bound); four
            // states' chains interleave. Each (state, slot) sum keeps its
            // term order, so the bits are those of `evaluate`.
            let mut j = 0;
            for (b, &key) in sc.touched.iter().enumerate() {
                let end = sc.ends[b] as usize;
                // The next block's coefficients, while this one is
                // evaluated: a block's first lines were misses.
                if let Some(&next) = sc.touched.get(b + 1) {
                    if next != outside {
                        prefetch(q.block_at(next as usize, nt));
                    }
                }
                if key == outside {
                    for &i in &sc.order[j..end] {
                        let i = i as usize;
                        out[i] = JointAction([batch.r1[i], batch.r2[i]]);
                    }
                    j = end;
                    continue;
                }
                let i0 = sc.order[j] as usize;
                let (block, rp) = (key as usize, sc.rps[i0]);
                let bx = self.partition.cell_box(sc.cells[i0]);
                // Explicit loops, not `array::map`: that stayed a call,
                // compiled without this function's AVX2.
                while j + 4 <= end {
                    let o = &sc.order[j..j + 4];
                    let idx = [o[0] as usize, o[1] as usize, o[2] as usize, o[3] as usize];
                    // Transposed (coordinate, state): the basis is built in lanes.
                    let rows = [&sc.chi[idx[0]], &sc.chi[idx[1]], &sc.chi[idx[2]], &sc.chi[idx[3]]];
                    let mut xt = [[0.0; 4]; N_CHI];
                    for (c, x) in xt.iter_mut().enumerate() {
                        let (lo, hi) = (bx.lo[c], bx.hi[c]);
                        for t in 0..4 {
                            x[t] = rows[t][c].max(lo).min(hi);
                        }
                    }
                    let f = [feat(idx[0]), feat(idx[1]), feat(idx[2]), feat(idx[3])];
                    let best = self.evaluate4(q, nt, block, rp, &xt, f);
                    for t in 0..4 {
                        out[idx[t]] = self.finish(sc.maps[idx[t]], rp, best[t]).0;
                    }
                    j += 4;
                }
                for &i in &sc.order[j..end] {
                    sc.left.push((i, bx.clamp(&sc.chi[i as usize])));
                }
                j = end;
                // The leftovers two at a time, now, while this block and
                // the one before it are in cache (at the end of the batch
                // they were cold); an odd one waits for the next block's.
                let mut p = 0;
                while p + 2 <= sc.left.len() {
                    let (a, b) = (&sc.left[p], &sc.left[p + 1]);
                    let (i, k) = (a.0 as usize, b.0 as usize);
                    let best = self.evaluate(
                        q,
                        nt,
                        [sc.keys[i] as usize, sc.keys[k] as usize],
                        [sc.rps[i], sc.rps[k]],
                        [&a.1, &b.1],
                        [feat(i), feat(k)],
                    );
                    out[i] = self.finish(sc.maps[i], sc.rps[i], best[0]).0;
                    out[k] = self.finish(sc.maps[k], sc.rps[k], best[1]).0;
                    p += 2;
                }
                sc.left.drain(..p);
            }
            if let [(i, x)] = sc.left[..] {
                let i = i as usize;
                let best = self.evaluate(q, nt, [sc.keys[i] as usize], [sc.rps[i]], [&x], [feat(i)]);
                out[i] = self.finish(sc.maps[i], sc.rps[i], best[0]).0;
            }
            sc.left.clear();
        }
        DECIDE_SCRATCH.set(scratch);
    }

    /// `Q` of all nine slots of `S` states of any blocks (clamped points
    /// `xs`), with the nine slots of a state as lanes: each term is a row
    /// of nine coefficients times one basis value. One state's nine sums in
    /// scalar form are nine chains of 36 dependent adds; as lanes they are
    /// two vectors and a scalar, and two states' chains interleave. Each
    /// (state, slot) sum keeps its order of operations (basis terms, then
    /// feature terms), as in `evaluate4`; unallowed slots are summed too,
    /// and their sums are never read.
    #[inline(always)]
    fn values<const S: usize>(
        &self,
        q: &StepQ,
        nt: usize,
        blocks: [usize; S],
        xs: [&[f64; N_CHI]; S],
        feat: [&[[f64; 3]; N_FEATURES]; S],
    ) -> [[f64; ACTION_SLOTS]; S] {
        let mut xt = [[0.0; S]; N_CHI];
        for (c, l) in xt.iter_mut().enumerate() {
            for s in 0..S {
                l[s] = xs[s][c];
            }
        }
        let mut bt = [[0.0; S]; N_BASIS];
        quadratic_basis_lanes(&xt, &mut bt);
        let mut coef: [&[f64]; S] = [&[]; S];
        for s in 0..S {
            coef[s] = q.block_at(blocks[s], nt);
        }
        // Slots 0..4 and 4..8 as two 4-lane vectors, slot 8 alone.
        let (mut lo, mut hi, mut last) = ([[0.0f64; 4]; S], [[0.0f64; 4]; S], [0.0f64; S]);
        for (i, b) in bt.iter().enumerate() {
            for s in 0..S {
                let row = &coef[s][i * ACTION_SLOTS..(i + 1) * ACTION_SLOTS];
                let (r0, r1) = (&row[..4], &row[4..8]);
                for t in 0..4 {
                    lo[s][t] += r0[t] * b[s];
                    hi[s][t] += r1[t] * b[s];
                }
                last[s] += row[8] * b[s];
            }
        }
        let mut acc = [[0.0f64; ACTION_SLOTS]; S];
        for s in 0..S {
            acc[s][..4].copy_from_slice(&lo[s]);
            acc[s][4..8].copy_from_slice(&hi[s]);
            acc[s][8] = last[s];
            if nt > N_BASIS {
                let mut lanes = [[0.0; 1]; ACTION_SLOTS];
                for (l, &a) in lanes.iter_mut().zip(&acc[s]) {
                    l[0] = a;
                }
                Self::add_features(&coef[s][N_BASIS * ACTION_SLOTS..], [feat[s]], &mut lanes);
                for (a, l) in acc[s].iter_mut().zip(lanes) {
                    *a = l[0];
                }
            }
        }
        acc
    }

    /// The minimal allowed slot and its value of each of `S` states
    /// ([`Self::values`], then the argmin over roll pair `rps[s]`'s slots).
    #[inline(always)]
    pub(super) fn evaluate<const S: usize>(
        &self,
        q: &StepQ,
        nt: usize,
        blocks: [usize; S],
        rps: [RollPair; S],
        xs: [&[f64; N_CHI]; S],
        feat: [&[[f64; 3]; N_FEATURES]; S],
    ) -> [(usize, f64); S] {
        let acc = self.values(q, nt, blocks, xs, feat);
        let mut best = [(0, 0.0); S];
        for s in 0..S {
            best[s] = argmin_allowed(&acc[s], allowed_slots(&self.rolls, rps[s]));
        }
        best
    }

    /// The step whose decoupled-value tables `q` reads: `Some(q.k)` when
    /// `q` has feature terms (the tables' coverage is checked where the
    /// evaluator and its `Q`s are paired: policy load, job context).
    #[inline(always)]
    fn feature_step(&self, q: &StepQ) -> Option<usize> {
        (q.n_terms() > N_BASIS && self.decoupled.as_ref().is_some_and(|d| d.covers(q.k))).then_some(q.k)
    }

    /// Canonical form, roll pair, Q block and clamped `chi` of a state,
    /// and with `features = Some(k)` its decoupled values at step `k`.
    #[inline(always)]
    fn locate(&self, s: &State, features: Option<usize>) -> Option<Located> {
        let (c, map) = self.sym.canonicalize(s);
        let rp = c.roll_pair();
        // Canonical states always have a kept roll pair and a kept cell.
        let rpi = self.sym.roll_pair_index(rp)?;
        let cell = self.partition.cell_of(&c.chi())?;
        let mut feat = [[0.0; 3]; N_FEATURES];
        if let (Some(k), Some(d)) = (features, &self.decoupled) {
            for (j, f) in feat.iter_mut().enumerate() {
                *f = Self::feature(d, k, map, j, &c.uav[j], c.v);
            }
        }
        Some(Located {
            map,
            rp,
            block: (rpi * self.partition.n_cells()) as u32 + cell,
            x: self.partition.clamp(cell, &c.chi()),
            feat,
        })
    }

    /// The decoupled values at step `k` of canonical UAV `j` (pose `u`,
    /// target speed `v`) of a state canonicalised by `map`. Each UAV's own
    /// altitude: a relabelled state's canonical UAV j is the caller's UAV
    /// 1 - j.
    #[inline(always)]
    fn feature(d: &DecoupledValues, k: usize, map: SymmetryMap, j: usize, u: &UavRel, v: f64) -> [f64; 3] {
        let swap = matches!(map, SymmetryMap::Relabel | SymmetryMap::ReflectRelabel) as usize;
        d.lookup(k, j ^ swap, u, v)
    }

    /// Adds the feature terms (rows 36, 37 of a 38-term block) to the nine
    /// sums of each of `L` states (`acc[slot][state]`): slot `(d1, d2)`
    /// reads UAV 1's value of action `d1` and UAV 2's of `d2`. After the
    /// basis terms, in one fixed order everywhere.
    #[inline(always)]
    fn add_features<const L: usize>(
        rows: &[f64],
        feat: [&[[f64; 3]; N_FEATURES]; L],
        acc: &mut [[f64; L]; ACTION_SLOTS],
    ) {
        for (slot, a) in acc.iter_mut().enumerate() {
            for t in 0..L {
                a[t] += rows[slot] * feat[t][0][slot / 3];
                a[t] += rows[ACTION_SLOTS + slot] * feat[t][1][slot % 3];
            }
        }
    }

    /// [`Self::evaluate`] of four states in one block (roll pair `rp`),
    /// given as clamped coordinates by (coordinate, state): the same
    /// arithmetic per state, interleaved.
    #[inline(always)]
    pub(super) fn evaluate4(
        &self,
        q: &StepQ,
        nt: usize,
        block: usize,
        rp: RollPair,
        xt: &[[f64; 4]; N_CHI],
        feat: [&[[f64; 3]; N_FEATURES]; 4],
    ) -> [(usize, f64); 4] {
        // Basis transposed (term, state) and sums as (slot, state): the
        // four states of a term are one 4-lane vector, the nine slots nine
        // independent accumulators.
        let mut bt = [[0.0; 4]; N_BASIS];
        quadratic_basis_lanes(xt, &mut bt);
        let block = q.block_at(block, nt);
        let mut sums = [[0.0f64; 4]; ACTION_SLOTS];
        mac4_allowed(&self.rolls, rp, &bt, block, &mut sums);
        if nt > N_BASIS {
            Self::add_features(&block[N_BASIS * ACTION_SLOTS..], feat, &mut sums);
        }
        // One block, so one roll pair and one mask for the four states.
        argmin_allowed4(&sums, [allowed_slots(&self.rolls, rp); 4])
    }

    /// Maps the canonical decision back to the state's own frame.
    #[inline(always)]
    fn finish(&self, map: SymmetryMap, rp: RollPair, (slot, v): (usize, f64)) -> (JointAction, f64) {
        match slot_action(&self.rolls, rp, slot) {
            Some(a) => (map.apply_action(a, &self.rolls), v),
            // All values NaN: hold the rolls (cannot happen for a validated
            // policy); the canonical rolls map back like any action.
            None => (map.apply_action(JointAction(rp.0), &self.rolls), f64::NAN),
        }
    }

    /// `Q(z, u)` of every allowed joint action, in the state's own frame
    /// (diagnostics: `tandem policy query --values`); empty for a state
    /// outside the policy's tables.
    pub fn action_values(&self, q: &StepQ, s: &State) -> Vec<(JointAction, f64)> {
        let Some(l) = self.locate(s, self.feature_step(q)) else {
            return Vec::new();
        };
        // The sums `evaluate` takes the minimum of, so the minimum here is
        // bit-identical to the value `decide` reports.
        let [acc] = self.values(q, q.n_terms(), [l.block as usize], [&l.x], [&l.feat]);
        (0..ACTION_SLOTS)
            .filter_map(|slot| {
                let a = slot_action(&self.rolls, l.rp, slot)?;
                Some((l.map.apply_action(a, &self.rolls), acc[slot]))
            })
            .collect()
    }

    /// `argmin_u Q(z, u)` for a state, with its minimal value. Ties go to
    /// the lowest slot, so decisions are deterministic.
    #[inline(always)]
    pub fn decide(&self, q: &StepQ, s: &State) -> (JointAction, f64) {
        match self.locate(s, self.feature_step(q)) {
            Some(l) => {
                let [best] = self.evaluate(q, q.n_terms(), [l.block as usize], [l.rp], [&l.x], [&l.feat]);
                self.finish(l.map, l.rp, best)
            }
            None => (JointAction([s.uav[0].roll, s.uav[1].roll]), f64::NAN),
        }
    }
}

/// Asks for `s` in L1 ahead of its use (a hint: no effect on results).
#[inline(always)]
fn prefetch(s: &[f64]) {
    #[cfg(target_arch = "x86_64")]
    for line in s.chunks(8) {
        // SAFETY: a prefetch only hints the cache; it never faults or
        // changes memory, and SSE is part of every x86_64 CPU.
        unsafe {
            std::arch::x86_64::_mm_prefetch::<{ std::arch::x86_64::_MM_HINT_T0 }>(line.as_ptr().cast());
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    let _ = s;
}

/// Reused buffers of [`QEvaluator::decide_all`], one set per thread.
#[derive(Default)]
struct DecideScratch {
    /// Canonical `chi` (not clamped): rows, so that a four-state group
    /// gathers four rows (columns were 28 scattered loads, from L2 at the
    /// paper's 10,000 states a task).
    chi: Vec<[f64; N_CHI]>,
    maps: Vec<SymmetryMap>,
    rps: Vec<RollPair>,
    /// Kept roll pair index, or [`NO_CELL`].
    rpi: Vec<u32>,
    cells: Vec<u32>,
    /// Decoupled values (only for a `Q` with feature terms).
    feat: Vec<[[f64; 3]; N_FEATURES]>,
    keys: Vec<u32>,
    /// Per block, zero outside `decide_all` (see there).
    count: Vec<u32>,
    /// The blocks of the batch, and where each one's run in `order` ends.
    touched: Vec<u32>,
    ends: Vec<u32>,
    order: Vec<u32>,
    /// The states left over from four-state groups, with their clamped points.
    left: Vec<(u32, [f64; N_CHI])>,
}

thread_local! {
    static DECIDE_SCRATCH: std::cell::Cell<DecideScratch> = std::cell::Cell::new(DecideScratch::default());
}

/// A state placed in the policy's tables (see [`QEvaluator::decide`]).
#[derive(Debug, Clone, Copy)]
pub(super) struct Located {
    pub(super) map: SymmetryMap,
    pub(super) rp: RollPair,
    /// `roll_pair_index * n_cells + cell`.
    pub(super) block: u32,
    pub(super) x: [f64; 7],
    /// Decoupled values of each UAV's three actions (zeros without features).
    pub(super) feat: [[f64; 3]; N_FEATURES],
}

/// A state coordinate outside the policy's domain (see
/// [`Controller::out_of_domain`]), in the frame of the state given.
///
/// [`Controller::out_of_domain`]: super::Controller::out_of_domain
#[derive(Debug, Clone, PartialEq)]
pub struct OutOfDomain {
    /// `x1`, `y1`, `x2`, `y2` or `v` (the order of `x1,y1,psi1,r1,x2,y2,psi2,r2,v`).
    pub field: &'static str,
    pub value: f64,
    /// The domain along this coordinate.
    pub lo: f64,
    pub hi: f64,
    /// What the policy evaluates instead (the clamp into the state's cell).
    pub clamped: f64,
}

impl QEvaluator {
    pub(super) fn out_of_domain(&self, s: &State) -> Vec<OutOfDomain> {
        use crate::regress::symmetry::SymmetryMap;
        let Some(l) = self.locate(s, None) else {
            return Vec::new();
        };
        let (reflect, relabel) = match l.map {
            SymmetryMap::Identity => (false, false),
            SymmetryMap::Reflect => (true, false),
            SymmetryMap::Relabel => (false, true),
            SymmetryMap::ReflectRelabel => (true, true),
        };
        let (c, _) = self.sym.canonicalize(s);
        let chi = c.chi();
        let hull = self.partition.hull();
        let names = [["x1", "y1"], ["x2", "y2"]];
        let mut out = Vec::new();
        for j in [0, 1, 3, 4, 6] {
            let (v, lo, hi) = (chi[j], hull.lo[j], hull.hi[j]);
            if v >= lo && v <= hi {
                continue;
            }
            let (field, neg) = match j {
                6 => ("v", false),
                _ => {
                    // Canonical UAV i is the caller's UAV i, or the other
                    // one when relabelled; reflection negates y.
                    let i = usize::from(j >= 3) ^ usize::from(relabel);
                    let is_y = j == 1 || j == 4;
                    (names[i][usize::from(is_y)], is_y && reflect)
                }
            };
            let (value, lo, hi, clamped) = if neg {
                (-v, -hi, -lo, -l.x[j])
            } else {
                (v, lo, hi, l.x[j])
            };
            out.push(OutOfDomain {
                field,
                value,
                lo,
                hi,
                clamped,
            });
        }
        // The caller's field order, whatever the relabelling did.
        let order = ["x1", "y1", "x2", "y2", "v"];
        out.sort_by_key(|o| order.iter().position(|&f| f == o.field));
        out
    }
}
