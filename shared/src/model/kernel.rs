//! The batched transition kernel: advance many target-centric states one
//! period (both UAVs and the target) and return the stage cost of each new
//! state. This is the hot loop of training and evaluation.
//!
//! Layout: structure of arrays ([`StateBatch`]), one `f64` column per
//! continuous coordinate plus two roll columns, so a pass streams through
//! contiguous memory and the per-state work (table lookups, Horner
//! polynomials, two `sin_cos`) has no pointer chasing. Each state owns a
//! random [`Stream`], so the bits of a state's path do not depend on how the
//! batch is chunked across threads.
//!
//! Draw order per transition (part of the reproducibility contract):
//! UAV 1 trajectory, UAV 1 airspeed, UAV 2 trajectory, UAV 2 airspeed,
//! target acceleration, target turn rate.

use crate::model::config::Config;
use crate::model::gec::{CostKind, Gec};
use crate::model::roll::{RollIndex, RollLibrary};
use crate::model::state::{JointAction, RollPair, State, UavRel};
use crate::model::target::{TargetControl, TargetModel, TargetState, TargetStep};
use crate::model::uav::UavModel;
use crate::num::rng::Stream;
use crate::num::trig::sin_cos;
use crate::num::trig::wrap_angle;

/// Everything one transition needs, built once per job.
#[derive(Debug, Clone)]
pub struct TransitionKernel {
    pub uav: UavModel,
    pub target: TargetModel,
    pub gec: Gec,
}

/// Many target-centric states, one column per coordinate.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct StateBatch {
    pub x1: Vec<f64>,
    pub y1: Vec<f64>,
    pub psi1: Vec<f64>,
    pub r1: Vec<RollIndex>,
    pub x2: Vec<f64>,
    pub y2: Vec<f64>,
    pub psi2: Vec<f64>,
    pub r2: Vec<RollIndex>,
    pub v: Vec<f64>,
}

/// A mutable window of a [`StateBatch`] (what one thread advances).
pub struct StateSliceMut<'a> {
    pub x1: &'a mut [f64],
    pub y1: &'a mut [f64],
    pub psi1: &'a mut [f64],
    pub r1: &'a mut [RollIndex],
    pub x2: &'a mut [f64],
    pub y2: &'a mut [f64],
    pub psi2: &'a mut [f64],
    pub r2: &'a mut [RollIndex],
    pub v: &'a mut [f64],
}

impl StateBatch {
    pub fn with_capacity(n: usize) -> Self {
        StateBatch {
            x1: Vec::with_capacity(n),
            y1: Vec::with_capacity(n),
            psi1: Vec::with_capacity(n),
            r1: Vec::with_capacity(n),
            x2: Vec::with_capacity(n),
            y2: Vec::with_capacity(n),
            psi2: Vec::with_capacity(n),
            r2: Vec::with_capacity(n),
            v: Vec::with_capacity(n),
        }
    }

    pub fn len(&self) -> usize {
        self.v.len()
    }

    pub fn is_empty(&self) -> bool {
        self.v.is_empty()
    }

    /// The states of points `chi = (x1, y1, psir1, x2, y2, psir2, v)`, all
    /// with roll pair `rp` (a task's start): the states
    /// `training::state_at` gives, a column at a time (a push per state
    /// was 3% of a training run).
    pub fn at_points(chi: &[[f64; 7]], rp: RollPair) -> Self {
        let col = |j: usize| chi.iter().map(|p| p[j]).collect::<Vec<f64>>();
        StateBatch {
            x1: col(0),
            y1: col(1),
            psi1: col(2),
            r1: vec![rp.0[0]; chi.len()],
            x2: col(3),
            y2: col(4),
            psi2: col(5),
            r2: vec![rp.0[1]; chi.len()],
            v: col(6),
        }
    }

    #[inline]
    pub fn push(&mut self, s: &State) {
        let [a, b] = s.uav;
        self.x1.push(a.x);
        self.y1.push(a.y);
        self.psi1.push(a.psi);
        self.r1.push(a.roll);
        self.x2.push(b.x);
        self.y2.push(b.y);
        self.psi2.push(b.psi);
        self.r2.push(b.roll);
        self.v.push(s.v);
    }

    /// State `i` (inlined: the decision loop reads every state this way,
    /// and as a call its result went through memory).
    #[inline(always)]
    pub fn get(&self, i: usize) -> State {
        State {
            uav: [
                UavRel {
                    x: self.x1[i],
                    y: self.y1[i],
                    psi: self.psi1[i],
                    roll: self.r1[i],
                },
                UavRel {
                    x: self.x2[i],
                    y: self.y2[i],
                    psi: self.psi2[i],
                    roll: self.r2[i],
                },
            ],
            v: self.v[i],
        }
    }

    pub fn as_mut_slice(&mut self) -> StateSliceMut<'_> {
        StateSliceMut {
            x1: &mut self.x1,
            y1: &mut self.y1,
            psi1: &mut self.psi1,
            r1: &mut self.r1,
            x2: &mut self.x2,
            y2: &mut self.y2,
            psi2: &mut self.psi2,
            r2: &mut self.r2,
            v: &mut self.v,
        }
    }

    /// Splits into windows of at most `chunk` states (for rayon).
    pub fn chunks_mut(&mut self, chunk: usize) -> Vec<StateSliceMut<'_>> {
        let chunk = chunk.max(1);
        let mut out = Vec::new();
        let mut rest = self.as_mut_slice();
        while !rest.v.is_empty() {
            let n = chunk.min(rest.v.len());
            let (head, tail) = rest.split_at(n);
            out.push(head);
            rest = tail;
        }
        out
    }
}

impl<'a> StateSliceMut<'a> {
    pub fn len(&self) -> usize {
        self.v.len()
    }

    pub fn is_empty(&self) -> bool {
        self.v.is_empty()
    }

    /// A shorter-lived window over the same states.
    pub fn reborrow(&mut self) -> StateSliceMut<'_> {
        StateSliceMut {
            x1: self.x1,
            y1: self.y1,
            psi1: self.psi1,
            r1: self.r1,
            x2: self.x2,
            y2: self.y2,
            psi2: self.psi2,
            r2: self.r2,
            v: self.v,
        }
    }

    /// Splits at `n` into two disjoint windows.
    pub fn split_at(self, n: usize) -> (StateSliceMut<'a>, StateSliceMut<'a>) {
        let (x1a, x1b) = self.x1.split_at_mut(n);
        let (y1a, y1b) = self.y1.split_at_mut(n);
        let (p1a, p1b) = self.psi1.split_at_mut(n);
        let (r1a, r1b) = self.r1.split_at_mut(n);
        let (x2a, x2b) = self.x2.split_at_mut(n);
        let (y2a, y2b) = self.y2.split_at_mut(n);
        let (p2a, p2b) = self.psi2.split_at_mut(n);
        let (r2a, r2b) = self.r2.split_at_mut(n);
        let (va, vb) = self.v.split_at_mut(n);
        (
            StateSliceMut {
                x1: x1a,
                y1: y1a,
                psi1: p1a,
                r1: r1a,
                x2: x2a,
                y2: y2a,
                psi2: p2a,
                r2: r2a,
                v: va,
            },
            StateSliceMut {
                x1: x1b,
                y1: y1b,
                psi1: p1b,
                r1: r1b,
                x2: x2b,
                y2: y2b,
                psi2: p2b,
                r2: r2b,
                v: vb,
            },
        )
    }
}

/// One chunk's random draws, as columns (see [`TransitionKernel::step`]).
struct Draws<'a> {
    bx1: &'a [f64],
    by1: &'a [f64],
    bp1: &'a [f64],
    bs1: &'a [f64],
    bx2: &'a [f64],
    by2: &'a [f64],
    bp2: &'a [f64],
    bs2: &'a [f64],
    acc: &'a [f64],
    turn: &'a [f64],
}

/// Why a batch step was refused (caller error, not a model condition).
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum KernelError {
    #[error(
        "batch columns disagree: {states} states, {actions} actions, {streams} streams, {costs} cost slots"
    )]
    Length {
        states: usize,
        actions: usize,
        streams: usize,
        costs: usize,
    },
    #[error("state {index}: action ({u1}, {u2}) is not allowed from roll pair ({r1}, {r2})")]
    Action {
        index: usize,
        r1: RollIndex,
        r2: RollIndex,
        u1: RollIndex,
        u2: RollIndex,
    },
}

impl TransitionKernel {
    pub fn new(cfg: &Config, lib: &RollLibrary) -> Self {
        TransitionKernel {
            uav: UavModel::new(cfg, lib),
            target: TargetModel::new(cfg),
            gec: Gec::new(cfg),
        }
    }

    /// Stage cost of a state.
    pub fn cost(&self, kind: CostKind, s: &State) -> f64 {
        let [a, b] = s.uav;
        self.gec.stage_cost(kind, a.x, a.y, b.x, b.y)
    }

    /// Advances every state of `batch` one period under its action, drawing
    /// from its own stream, and writes the new state's stage cost.
    pub fn step(
        &self,
        batch: &mut StateSliceMut<'_>,
        actions: &[JointAction],
        streams: &mut [Stream],
        kind: CostKind,
        costs: &mut [f64],
    ) -> Result<(), KernelError> {
        let n = batch.len();
        if actions.len() != n || streams.len() != n || costs.len() != n {
            return Err(KernelError::Length {
                states: n,
                actions: actions.len(),
                streams: streams.len(),
                costs: costs.len(),
            });
        }
        let rolls = &self.uav.rolls;
        for (i, a) in actions.iter().enumerate() {
            let (r1, r2) = (batch.r1[i], batch.r2[i]);
            let [u1, u2] = a.0;
            if !rolls.is_allowed(r1, u1) || !rolls.is_allowed(r2, u2) {
                return Err(KernelError::Action {
                    index: i,
                    r1,
                    r2,
                    u1,
                    u2,
                });
            }
        }
        dispatch_avx2!(
            self.step_avx2(batch, actions, streams, kind, costs),
            self.step_portable(batch, actions, streams, kind, costs)
        );
        Ok(())
    }

    /// The kernel body compiled for AVX2. Rust never contracts `a * b + c`
    /// into an FMA, so this gives the same bits as the portable build.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    unsafe fn step_avx2(
        &self,
        batch: &mut StateSliceMut<'_>,
        actions: &[JointAction],
        streams: &mut [Stream],
        kind: CostKind,
        costs: &mut [f64],
    ) {
        self.step_portable(batch, actions, streams, kind, costs)
    }

    /// Works in chunks: a scalar pass draws the randomness and evaluates the
    /// per-trajectory tables (gathers, a 128-bit LCG); a branch-free pass
    /// over the chunk's columns does the geometry and the cost, which the
    /// compiler vectorises.
    #[inline(always)]
    fn step_portable(
        &self,
        batch: &mut StateSliceMut<'_>,
        actions: &[JointAction],
        streams: &mut [Stream],
        kind: CostKind,
        costs: &mut [f64],
    ) {
        const CHUNK: usize = 64;
        let n = batch.len();
        let mut bx1 = [0.0f64; CHUNK];
        let mut by1 = [0.0f64; CHUNK];
        let mut bp1 = [0.0f64; CHUNK];
        let mut bx2 = [0.0f64; CHUNK];
        let mut by2 = [0.0f64; CHUNK];
        let mut bp2 = [0.0f64; CHUNK];
        let mut bs1 = [0.0f64; CHUNK];
        let mut bs2 = [0.0f64; CHUNK];
        let mut acc = [0.0f64; CHUNK];
        let mut turn = [0.0f64; CHUNK];
        let barrier = kind == CostKind::Barrier;
        let mut lo = 0;
        while lo < n {
            let m = CHUNK.min(n - lo);
            let mut all_small = true;
            for j in 0..m {
                let i = lo + j;
                let [u1, u2] = actions[i].0;
                // A local copy, written back once: through the slice, the
                // generator went to memory after every draw (the stores to
                // the roll columns might alias it, as far as the compiler
                // knows).
                let mut rng = streams[i].clone();
                let b1 = self.uav.sample_displacement(batch.r1[i], u1, &mut rng);
                let b2 = self.uav.sample_displacement(batch.r2[i], u2, &mut rng);
                let c = self.target.sample_control(batch.v[i], &mut rng);
                streams[i] = rng;
                (bx1[j], by1[j], bp1[j], bs1[j]) = (b1.dx, b1.dy, b1.tan_integral, b1.airspeed);
                (bx2[j], by2[j], bp2[j], bs2[j]) = (b2.dx, b2.dy, b2.tan_integral, b2.airspeed);
                (acc[j], turn[j]) = (c.a, c.w);
                all_small &= self.target.series_ok(c.w);
                batch.r1[i] = u1;
                batch.r2[i] = u2;
            }
            let d = Draws {
                bx1: &bx1[..m],
                by1: &by1[..m],
                bp1: &bp1[..m],
                bs1: &bs1[..m],
                bx2: &bx2[..m],
                by2: &by2[..m],
                bp2: &bp2[..m],
                bs2: &bs2[..m],
                acc: &acc[..m],
                turn: &turn[..m],
            };
            let (_, mut rest) = batch.reborrow().split_at(lo);
            let (mut cols, _) = rest.reborrow().split_at(m);
            let cost = &mut costs[lo..lo + m];
            // Monomorphised per case so the loop body has no branches left.
            match (all_small, barrier) {
                (true, true) => self.geometry::<true, true>(&d, &mut cols, cost),
                (true, false) => self.geometry::<true, false>(&d, &mut cols, cost),
                (false, true) => self.geometry::<false, true>(&d, &mut cols, cost),
                (false, false) => self.geometry::<false, false>(&d, &mut cols, cost),
            }
            lo += m;
        }
    }

    /// The branch-free pass: target advance, frame change, wrap, cost.
    /// `SERIES`: every turn in the chunk admits the series form (the common
    /// case; the closed form is for custom configs with `|w Ts| >= 0.5`).
    #[inline(always)]
    fn geometry<const SERIES: bool, const BARRIER: bool>(
        &self,
        d: &Draws<'_>,
        b: &mut StateSliceMut<'_>,
        cost: &mut [f64],
    ) {
        let m = cost.len();
        let (x1, y1, p1) = (&mut b.x1[..m], &mut b.y1[..m], &mut b.psi1[..m]);
        let (x2, y2, p2) = (&mut b.x2[..m], &mut b.y2[..m], &mut b.psi2[..m]);
        let v = &mut b.v[..m];
        for j in 0..m {
            let c = TargetControl {
                a: d.acc[j],
                w: d.turn[j],
            };
            let t = if SERIES {
                self.target.advance_series(v[j], c)
            } else {
                self.target.advance(v[j], c)
            };
            // New positions in the old target frame, then into the new one.
            let (s1, c1) = sin_cos(p1[j]);
            let (s2, c2) = sin_cos(p2[j]);
            let (st, ct) = (t.sin, t.cos);
            let px1 = x1[j] + c1 * d.bx1[j] - s1 * d.by1[j] - t.dx;
            let py1 = y1[j] + s1 * d.bx1[j] + c1 * d.by1[j] - t.dy;
            let px2 = x2[j] + c2 * d.bx2[j] - s2 * d.by2[j] - t.dx;
            let py2 = y2[j] + s2 * d.bx2[j] + c2 * d.by2[j] - t.dy;
            let (nx1, ny1) = (ct * px1 + st * py1, -st * px1 + ct * py1);
            let (nx2, ny2) = (ct * px2 + st * py2, -st * px2 + ct * py2);
            x1[j] = nx1;
            y1[j] = ny1;
            p1[j] = wrap_angle(p1[j] + self.uav.heading_change(d.bp1[j], d.bs1[j]) - t.dpsi);
            x2[j] = nx2;
            y2[j] = ny2;
            p2[j] = wrap_angle(p2[j] + self.uav.heading_change(d.bp2[j], d.bs2[j]) - t.dpsi);
            v[j] = t.v;
            let g = self.gec.fused_trace(nx1, ny1, nx2, ny2);
            cost[j] = if BARRIER {
                g + self.gec.barrier(nx1, ny1, nx2, ny2)
            } else {
                g
            };
        }
    }

    /// The target's motion in the transition `step_one(s, a, rng)` would
    /// make, from a copy of `rng` (the caller's stream is not advanced). It
    /// replays the kernel's draw order, so the result is the exact target
    /// displacement behind the new target-centric state.
    pub fn target_motion(&self, s: &State, a: JointAction, rng: &Stream) -> TargetStep {
        let mut probe = rng.clone();
        let _ = self.uav.sample_displacement(s.uav[0].roll, a.0[0], &mut probe);
        let _ = self.uav.sample_displacement(s.uav[1].roll, a.0[1], &mut probe);
        let c = self.target.sample_control(s.v, &mut probe);
        self.target.advance(s.v, c)
    }

    /// A world-frame target state moved by a [`TargetStep`] (given in the
    /// target's start frame).
    pub fn move_target(t: &TargetState, d: &TargetStep) -> TargetState {
        let (sn, cs) = sin_cos(t.psi);
        TargetState {
            x: t.x + cs * d.dx - sn * d.dy,
            y: t.y + sn * d.dx + cs * d.dy,
            psi: wrap_angle(t.psi + d.dpsi),
            v: d.v,
        }
    }

    /// One transition of a single state (same draws as the batch path).
    pub fn step_one(
        &self,
        s: &State,
        a: JointAction,
        rng: &mut Stream,
        kind: CostKind,
    ) -> Result<(State, f64), KernelError> {
        let mut b = StateBatch::with_capacity(1);
        b.push(s);
        let mut cost = [0.0];
        self.step(
            &mut b.as_mut_slice(),
            &[a],
            std::slice::from_mut(rng),
            kind,
            &mut cost,
        )?;
        Ok((b.get(0), cost[0]))
    }
}

/// The quick preset and its kernel on a 10-trajectory roll library: the
/// models every unit test above the kernel flies, built in milliseconds.
#[cfg(test)]
pub(crate) fn quick_test_kernel() -> (Config, TransitionKernel) {
    let mut cfg = Config::preset("quick").unwrap();
    cfg.roll_library.trajectories = 10;
    let lib = RollLibrary::synthesize(&cfg).unwrap();
    let k = TransitionKernel::new(&cfg, &lib);
    (cfg, k)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::target::TargetState;
    use crate::model::uav::UavPose;
    use crate::num::rng::{Purpose, StreamKey};

    use super::quick_test_kernel as kernel;

    fn states(n: usize) -> (StateBatch, Vec<JointAction>) {
        let mut rng = Stream::new(1, Purpose::Test, &[]);
        let mut b = StateBatch::with_capacity(n);
        let mut acts = Vec::with_capacity(n);
        for _ in 0..n {
            let u = |rng: &mut Stream| UavRel {
                x: rng.uniform_in(-150.0, 150.0),
                y: rng.uniform_in(-150.0, 150.0),
                psi: rng.uniform_in(-std::f64::consts::PI, std::f64::consts::PI),
                roll: rng.below(5) as u8,
            };
            let s = State {
                uav: [u(&mut rng), u(&mut rng)],
                v: rng.uniform_in(4.5, 12.5),
            };
            let pick = |r: u8, rng: &mut Stream| (r as i32 + rng.below(3) as i32 - 1).clamp(0, 4) as u8;
            acts.push(JointAction([
                pick(s.uav[0].roll, &mut rng),
                pick(s.uav[1].roll, &mut rng),
            ]));
            b.push(&s);
        }
        (b, acts)
    }

    /// A task's start batch built a column at a time is the batch of its
    /// states pushed one by one.
    #[test]
    fn batch_at_points_is_the_pushed_states() {
        let (b, _) = states(37);
        let chi: Vec<[f64; 7]> = (0..b.len()).map(|i| b.get(i).chi()).collect();
        let rp = crate::model::state::RollPair([3, 1]);
        let mut pushed = StateBatch::with_capacity(chi.len());
        for p in &chi {
            pushed.push(&crate::rmc::training::state_at(p, rp));
        }
        assert_eq!(StateBatch::at_points(&chi, rp), pushed);
        assert!(StateBatch::at_points(&[], rp).is_empty());
    }

    #[test]
    fn batch_step_equals_world_frame_composition() {
        // The target-centric update must equal stepping each vehicle in a
        // world frame (same draws, same order) and re-expressing.
        let (_, k) = kernel();
        let (mut b, acts) = states(200);
        let before = b.clone();
        let key = StreamKey::new(3, Purpose::Test, &[]);
        let mut streams: Vec<Stream> = (0..200).map(|i| key.stream(i)).collect();
        let mut costs = vec![0.0; 200];
        k.step(
            &mut b.as_mut_slice(),
            &acts,
            &mut streams,
            CostKind::Plain,
            &mut costs,
        )
        .unwrap();
        for i in 0..200 {
            let s = before.get(i);
            let t0 = TargetState {
                x: 0.0,
                y: 0.0,
                psi: 0.0,
                v: s.v,
            };
            let mut rng = key.stream(i as u64);
            let p1 = k.uav.step(s.uav[0].to_world(&t0), acts[i].0[0], &mut rng);
            let p2 = k.uav.step(s.uav[1].to_world(&t0), acts[i].0[1], &mut rng);
            let t1 = k.target.step(t0, &mut rng);
            let want = State::from_world(&[p1, p2], &t1);
            let got = b.get(i);
            for j in 0..2 {
                assert!((got.uav[j].x - want.uav[j].x).abs() < 1e-9);
                assert!((got.uav[j].y - want.uav[j].y).abs() < 1e-9);
                assert!(wrap_angle(got.uav[j].psi - want.uav[j].psi).abs() < 1e-12);
                assert_eq!(got.uav[j].roll, want.uav[j].roll);
            }
            assert_eq!(got.v, want.v);
            assert!((costs[i] - k.cost(CostKind::Plain, &want)).abs() < 1e-9 * costs[i]);
            let _: UavPose = p1;
        }
    }

    #[test]
    fn target_motion_replays_the_kernel_target() {
        // World target from `target_motion`, UAVs placed from the new
        // relative state, must equal stepping every vehicle in the world.
        let (_, k) = kernel();
        let (b, acts) = states(100);
        let key = StreamKey::new(8, Purpose::Test, &[]);
        for (i, &a) in acts.iter().enumerate() {
            let s = b.get(i);
            let t0 = TargetState {
                x: 30.0,
                y: -20.0,
                psi: 0.7,
                v: s.v,
            };
            let mut rng = key.stream(i as u64);
            let d = k.target_motion(&s, a, &rng);
            let (next, _) = k.step_one(&s, a, &mut rng, CostKind::Plain).unwrap();
            let t1 = TransitionKernel::move_target(&t0, &d);
            let mut w = key.stream(i as u64);
            let p1 = k.uav.step(s.uav[0].to_world(&t0), a.0[0], &mut w);
            let p2 = k.uav.step(s.uav[1].to_world(&t0), a.0[1], &mut w);
            let t_ref = k.target.step(t0, &mut w);
            assert!((t1.x - t_ref.x).abs() < 1e-9 && (t1.y - t_ref.y).abs() < 1e-9);
            assert!(wrap_angle(t1.psi - t_ref.psi).abs() < 1e-12);
            assert_eq!(t1.v, next.v);
            for (p, rel) in [(p1, next.uav[0]), (p2, next.uav[1])] {
                let q = rel.to_world(&t1);
                assert!((q.x - p.x).abs() < 1e-9 && (q.y - p.y).abs() < 1e-9);
            }
        }
    }

    #[test]
    fn chunking_does_not_change_bits() {
        let (_, k) = kernel();
        let (b0, acts) = states(1000);
        let key = StreamKey::new(5, Purpose::Test, &[]);
        let run = |chunk: usize| {
            let mut b = b0.clone();
            let mut streams: Vec<Stream> = (0..1000).map(|i| key.stream(i)).collect();
            let mut costs = vec![0.0; 1000];
            let mut off = 0;
            let mut st = &mut streams[..];
            let mut co = &mut costs[..];
            for mut c in b.chunks_mut(chunk) {
                let n = c.len();
                let (s_head, s_tail) = st.split_at_mut(n);
                let (c_head, c_tail) = co.split_at_mut(n);
                k.step(&mut c, &acts[off..off + n], s_head, CostKind::Barrier, c_head)
                    .unwrap();
                st = s_tail;
                co = c_tail;
                off += n;
            }
            (b, costs)
        };
        let (a, ca) = run(1000);
        let (b, cb) = run(37);
        assert_eq!(a, b);
        assert_eq!(
            ca.iter().map(|c| c.to_bits()).collect::<Vec<_>>(),
            cb.iter().map(|c| c.to_bits()).collect::<Vec<_>>()
        );
    }

    #[test]
    fn dispatched_and_portable_builds_agree_bit_for_bit() {
        // The AVX2 build (when the CPU has it) must not change a single bit,
        // or policies would depend on the machine that trained them.
        for turn_rate_max in [0.2, 1.0] {
            let mut cfg = Config::preset("quick").unwrap();
            cfg.roll_library.trajectories = 10;
            cfg.target.turn_rate_max = turn_rate_max; // 1.0 exercises the closed form
            let lib = RollLibrary::synthesize(&cfg).unwrap();
            let k = TransitionKernel::new(&cfg, &lib);
            let (b0, acts) = states(300);
            let key = StreamKey::new(6, Purpose::Test, &[]);
            let mut a = b0.clone();
            let mut sa: Vec<Stream> = (0..300).map(|i| key.stream(i)).collect();
            let mut ca = vec![0.0; 300];
            k.step(&mut a.as_mut_slice(), &acts, &mut sa, CostKind::Barrier, &mut ca)
                .unwrap();
            let mut b = b0.clone();
            let mut sb: Vec<Stream> = (0..300).map(|i| key.stream(i)).collect();
            let mut cb = vec![0.0; 300];
            k.step_portable(&mut b.as_mut_slice(), &acts, &mut sb, CostKind::Barrier, &mut cb);
            assert_eq!(a, b);
            assert!(ca.iter().zip(&cb).all(|(x, y)| x.to_bits() == y.to_bits()));
        }
    }

    #[test]
    fn rejects_bad_inputs() {
        let (_, k) = kernel();
        let (mut b, mut acts) = states(3);
        let mut streams: Vec<Stream> = (0..3).map(|i| Stream::new(1, Purpose::Test, &[i])).collect();
        let mut costs = vec![0.0; 2];
        assert!(matches!(
            k.step(
                &mut b.as_mut_slice(),
                &acts,
                &mut streams,
                CostKind::Plain,
                &mut costs
            ),
            Err(KernelError::Length { .. })
        ));
        let mut costs = vec![0.0; 3];
        let r = b.r1[1];
        acts[1].0[0] = if r >= 2 { r - 2 } else { r + 2 };
        assert!(matches!(
            k.step(
                &mut b.as_mut_slice(),
                &acts,
                &mut streams,
                CostKind::Plain,
                &mut costs
            ),
            Err(KernelError::Action { index: 1, .. })
        ));
    }
}
