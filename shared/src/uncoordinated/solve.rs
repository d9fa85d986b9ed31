//! The grid value iteration: the context (grid, samples, mirror
//! reduction), one chunk task, a step's assembly, and the local solve.

use super::{context::*, grid::*, policy::*, sampler::*};
use crate::model::config::Config;
use crate::model::gec::Gec;
use crate::model::roll::{RollIndex, RollLibrary, RollSet};
use crate::model::target::{TargetControl, TargetModel};
use crate::model::uav::UavModel;
use crate::num::rng::{Purpose, Stream, StreamKey};
use crate::num::trig::sin_cos;
use rayon::prelude::*;
use std::collections::HashMap;

/// The mirror permutation of a library: for each pair slot, `perm[j]` is the
/// trajectory of the mirror pair equal to the negation of trajectory `j`.
/// `None` when some pair has no exact mirror (then reflection is only
/// approximately a symmetry and the solver computes every state).
pub(super) fn library_mirror(lib: &RollLibrary) -> Option<Vec<Vec<u32>>> {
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
        perm[crate::model::roll::RollSet::pair_slot(r, u)] = p;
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
    pub(super) fn chunk_range(&self, chunk: u32) -> (u64, u64) {
        let lo = chunk as u64 * self.chunk_states;
        (lo, (lo + self.chunk_states).min(self.computed))
    }

    /// The (block, position range) pieces of a range of computed states.
    pub(super) fn pieces(&self, lo: u64, hi: u64) -> Vec<(usize, usize, usize)> {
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
    /// [`crate::model::kernel::TransitionKernel::step_one`] with the position left free.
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
    pub(super) fn run_piece(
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
        if let Some(qa) = scratch.q_all.as_mut() {
            qa.clear();
            qa.resize(3 * n, f32::NAN);
        }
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
                // Every action's value, when asked for (SPEC 6.1 features):
                // slot `u - r + 1` of the state's three.
                let du = iu + 1 - ir;
                for (i, a) in acc.iter().enumerate() {
                    let q = cost[s0 + i] + a * inv_n;
                    let j = s0 - p0 + i;
                    if let Some(qa) = scratch.q_all.as_mut() {
                        qa[3 * j + du] = q as f32;
                    }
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

    /// [`Self::run_piece`] over every piece of `task`'s chunk; `each` sees
    /// a piece's block, first position and the scratch it left.
    fn run_pieces(
        &self,
        task: UncoordinatedTask,
        v_next: &[f32],
        scratch: &mut Scratch,
        values: &mut Vec<f32>,
        actions: &mut Vec<u8>,
        mut each: impl FnMut(usize, usize, &Scratch),
    ) -> Result<(), UncoordinatedError> {
        let (lo, hi) = self.chunk_range(task.chunk);
        for (b, p0, p1) in self.pieces(lo, hi) {
            self.run_piece(task, b, (p0, p1), v_next, scratch, values, actions)?;
            each(b, p0, scratch);
        }
        Ok(())
    }

    pub(super) fn check_task(&self, task: UncoordinatedTask) -> Result<(), UncoordinatedError> {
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
pub(super) struct Scratch {
    samples: Vec<GridSample>,
    planes: Vec<usize>,
    acc: Vec<f64>,
    best: Vec<f64>,
    best_u: Vec<u8>,
    /// `Q_k(state, u)` of the piece's states, three slots each (`u - r + 1`,
    /// NaN where not allowed); only when [`action_values`] asks.
    q_all: Option<Vec<f32>>,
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
    ctx.run_pieces(
        task,
        &v_next.values,
        &mut scratch,
        &mut values,
        &mut actions,
        |_, _, _| {},
    )?;
    Ok(ChunkResult {
        task,
        values,
        actions,
    })
}

/// `Q_k(state, u)` of every grid state and allowed action of `altitude`
/// given `V_{k+1}`, three slots per state (`u - r + 1`, NaN where `u` is
/// not allowed): the single-UAV action values of SPEC 6.1's features. The
/// same draws and arithmetic as [`run_chunk`] (so `min_u` of a state's
/// slots is its `V_k`, bit for bit), chunks in parallel on the current
/// rayon pool, mirror states filled in under `Reduce`.
pub fn action_values(
    ctx: &UncoordinatedContext,
    altitude: usize,
    k: usize,
    v_next: &ValueTable,
) -> Result<Vec<f32>, UncoordinatedError> {
    let tasks = ctx.tasks(altitude, k);
    if let Some(&t) = tasks.first() {
        ctx.check_task(t)?;
    }
    if v_next.altitude != altitude || v_next.k != k + 1 || v_next.values.len() != ctx.grid.n_states() {
        return Err(UncoordinatedError::Table(format!(
            "action values of step {k} at altitude index {altitude} need that altitude's V_{} over the grid",
            k + 1
        )));
    }
    let pieces = tasks
        .par_iter()
        .map(|&t| {
            let mut scratch = Scratch {
                q_all: Some(Vec::new()),
                ..Scratch::default()
            };
            let (mut values, mut actions) = (Vec::new(), Vec::new());
            let mut out = Vec::new();
            ctx.run_pieces(
                t,
                &v_next.values,
                &mut scratch,
                &mut values,
                &mut actions,
                |b, p0, sc| out.push((b, p0, sc.q_all.clone().unwrap_or_default())),
            )?;
            Ok(out)
        })
        .collect::<Result<Vec<_>, UncoordinatedError>>()?;
    let g = &ctx.grid;
    let plane = g.plane();
    let mut q = vec![f32::NAN; 3 * g.n_states()];
    for (b, p0, qa) in pieces.into_iter().flatten() {
        let at = 3 * (b * plane + p0);
        q[at..at + qa.len()].copy_from_slice(&qa);
    }
    if ctx.mode == MirrorMode::Reduce {
        g.for_each_mirror_copy(|dst, src| {
            // The mirror action of slot `d` is slot `2 - d`.
            for d in 0..3 {
                q[3 * dst + d] = q[3 * src + 2 - d];
            }
        });
    }
    Ok(q)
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
        g.for_each_mirror_copy(|dst, src| {
            values[dst] = values[src];
            actions[dst] = g.mirror_roll(actions[src] as usize) as u8;
        });
    }
    Ok(ValueTable {
        altitude,
        k,
        values,
        actions,
    })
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
