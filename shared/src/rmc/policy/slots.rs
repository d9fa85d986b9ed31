//! Action slots: the numbering of a roll pair's nine joint actions, the
//! masks of the allowed ones, and the branch-free argmin and multiply-add
//! lanes over them. Pure slot arithmetic, below the `Q` tables that are
//! laid out by slot and the evaluator that runs the lanes.

use crate::model::roll::{RollIndex, RollSet};
use crate::model::state::{JointAction, RollPair};
use crate::regress::basis::N_BASIS;

/// Joint action slots per roll pair: `(u1 - r1 + 1) * 3 + (u2 - r2 + 1)`.
pub const ACTION_SLOTS: usize = 9;

/// The slot of action `a` from roll pair `rp` (`a` must be allowed).
#[inline(always)]
pub fn action_slot(rp: RollPair, a: JointAction) -> usize {
    (a.0[0] as usize + 1 - rp.0[0] as usize) * 3 + (a.0[1] as usize + 1 - rp.0[1] as usize)
}

/// The action in `slot` from `rp`, if it is allowed.
#[inline(always)]
pub fn slot_action(rolls: &RollSet, rp: RollPair, slot: usize) -> Option<JointAction> {
    let u1 = rp.0[0] as i32 + (slot / 3) as i32 - 1;
    let u2 = rp.0[1] as i32 + (slot % 3) as i32 - 1;
    let n = rolls.len() as i32;
    (u1 >= 0 && u1 < n && u2 >= 0 && u2 < n).then_some(JointAction([u1 as RollIndex, u2 as RollIndex]))
}

/// Bit `slot` set when [`slot_action`] of `slot` from `rp` is allowed: the
/// argmin's filter as one mask per state instead of nine range checks.
#[inline(always)]
pub(super) fn allowed_slots(rolls: &RollSet, rp: RollPair) -> u16 {
    // Bit `d` of a side: offset `d` allowed for that UAV ([`allowed_span`]).
    let side = |r: RollIndex| -> u16 {
        let (first, count) = allowed_span(rolls, r);
        ((1u16 << count) - 1) << first
    };
    let (rows, cols) = (side(rp.0[0]), side(rp.0[1]));
    let mut m = 0u16;
    for row in 0..3 {
        if rows >> row & 1 == 1 {
            m |= cols << (3 * row);
        }
    }
    m
}

/// The lowest slot of minimal value among the `allowed` ones (NaN never
/// wins; `usize::MAX` when none is finite and below infinity).
#[inline(always)]
pub(super) fn argmin_allowed(acc: &[f64; ACTION_SLOTS], allowed: u16) -> (usize, f64) {
    // Branch-free (selects, not jumps): which slot wins is data-dependent
    // and mispredicted often enough to cost 7% of a training run.
    let (mut bs, mut bv) = (usize::MAX, f64::INFINITY);
    for (slot, &v) in acc.iter().enumerate() {
        let take = (v < bv) & (allowed >> slot & 1 == 1);
        bs = if take { slot } else { bs };
        bv = if take { v } else { bv };
    }
    (bs, bv)
}

/// [`argmin_allowed`] of four states at once, `sums[slot][state]`: the
/// same choice per state, as 4-lane bit selects (one state at a time, the
/// nine slots' scalar selects were 5% of a training run; written with
/// masks because the compiler leaves boolean selects scalar here). An
/// unallowed slot competes as `+inf`, which never beats the running
/// minimum (it starts at `+inf`), exactly as a skipped slot; the value kept
/// is the slot's own.
#[inline(always)]
pub(super) fn argmin_allowed4(sums: &[[f64; 4]; ACTION_SLOTS], allowed: [u16; 4]) -> [(usize, f64); 4] {
    let select = |m: u64, a: f64, b: f64| f64::from_bits((a.to_bits() & m) | (b.to_bits() & !m));
    let allowed = allowed.map(u64::from);
    let inf = f64::INFINITY;
    let (mut bs, mut bc, mut bv) = ([u64::MAX; 4], [inf; 4], [inf; 4]);
    for (slot, v) in sums.iter().enumerate() {
        let ok: [u64; 4] = std::array::from_fn(|t| 0u64.wrapping_sub((allowed[t] >> slot) & 1));
        let c: [f64; 4] = std::array::from_fn(|t| select(ok[t], v[t], inf));
        let take: [u64; 4] = std::array::from_fn(|t| 0u64.wrapping_sub((c[t] < bc[t]) as u64));
        for t in 0..4 {
            bc[t] = select(take[t], c[t], bc[t]);
            bv[t] = select(take[t], v[t], bv[t]);
            bs[t] = (slot as u64 & take[t]) | (bs[t] & !take[t]);
        }
    }
    std::array::from_fn(|t| (usize::try_from(bs[t]).unwrap_or(usize::MAX), bv[t]))
}

/// The allowed offsets `d = u - r + 1` of one UAV at roll `r`, as
/// `(first, count)`: `d = 0` needs a roll below, `d = 2` one above.
#[inline(always)]
pub(super) fn allowed_span(rolls: &RollSet, r: RollIndex) -> (usize, usize) {
    let first = usize::from(r == 0);
    let end: usize = if (r as usize + 1) < rolls.len() { 3 } else { 2 };
    (first, end.saturating_sub(first))
}

/// Four states' sums of the slots `d1 * 3 + d2` with `d1` in
/// `A1..A1 + N1` and `d2` in `A2..A2 + N2`, term by term in the block's
/// order (each sum's order of operations is that of the nine-slot loop;
/// the other slots are not touched). Constant spans, so each case is
/// unrolled with its sums in registers.
#[inline(always)]
fn mac4<const A1: usize, const N1: usize, const A2: usize, const N2: usize>(
    bt: &[[f64; 4]; N_BASIS],
    block: &[f64],
    sums: &mut [[f64; 4]; ACTION_SLOTS],
) {
    for (bv, row) in bt.iter().zip(block.chunks_exact(ACTION_SLOTS)) {
        for d1 in A1..A1 + N1 {
            for d2 in A2..A2 + N2 {
                let s = d1 * 3 + d2;
                let r = row[s];
                for t in 0..4 {
                    sums[s][t] += r * bv[t];
                }
            }
        }
    }
}

/// The basis sums of the allowed slots of roll pair `rp` for four states
/// of one block (basis `bt` by (term, state)): a UAV at an end of the roll
/// set has two actions, not three, so a block at an end needs six or four
/// of the nine sums. Unallowed sums are left as they are; the argmin masks
/// them.
#[inline(always)]
pub(super) fn mac4_allowed(
    rolls: &RollSet,
    rp: RollPair,
    bt: &[[f64; 4]; N_BASIS],
    block: &[f64],
    sums: &mut [[f64; 4]; ACTION_SLOTS],
) {
    match (allowed_span(rolls, rp.0[0]), allowed_span(rolls, rp.0[1])) {
        ((0, 3), (0, 3)) => mac4::<0, 3, 0, 3>(bt, block, sums),
        ((0, 3), (1, 2)) => mac4::<0, 3, 1, 2>(bt, block, sums),
        ((0, 3), (0, 2)) => mac4::<0, 3, 0, 2>(bt, block, sums),
        ((1, 2), (0, 3)) => mac4::<1, 2, 0, 3>(bt, block, sums),
        ((1, 2), (1, 2)) => mac4::<1, 2, 1, 2>(bt, block, sums),
        ((1, 2), (0, 2)) => mac4::<1, 2, 0, 2>(bt, block, sums),
        ((0, 2), (0, 3)) => mac4::<0, 2, 0, 3>(bt, block, sums),
        ((0, 2), (1, 2)) => mac4::<0, 2, 1, 2>(bt, block, sums),
        ((0, 2), (0, 2)) => mac4::<0, 2, 0, 2>(bt, block, sums),
        // A one-roll set: every slot, of which the argmin keeps one.
        _ => mac4::<0, 3, 0, 3>(bt, block, sums),
    }
}
