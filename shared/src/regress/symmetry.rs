//! Symmetry reductions (SPEC 6) and canonicalisation at evaluation time.
//!
//! Two maps act on states: reflection `R` about the target's x-axis (exact)
//! and relabelling `S` of the UAVs (approximate: `h1 != h2`). They commute
//! and are involutions, so the group is `{I, R, S, RS}` and each element is
//! its own inverse. A mode keeps a set of roll pairs and quadrant pairs that
//! meets every orbit; a state is mapped to a representative in that set, the
//! action is decided there and mapped back with the same element.

use crate::model::config::Symmetry;
use crate::model::roll::RollSet;
use crate::model::state::{reflect_angle, JointAction, RollPair, State, UavRel};
use crate::regress::mesh::{kept_quadrant_pairs, quadrant};

/// An element of `{I, R, S, RS}`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SymmetryMap {
    Identity,
    Reflect,
    Relabel,
    ReflectRelabel,
}

impl SymmetryMap {
    /// Preference order: exact maps before the approximate relabelling.
    const ORDER: [SymmetryMap; 4] = [
        SymmetryMap::Identity,
        SymmetryMap::Reflect,
        SymmetryMap::ReflectRelabel,
        SymmetryMap::Relabel,
    ];

    /// Whether the map reflects, and whether it relabels.
    #[inline(always)]
    fn parts(self) -> (bool, bool) {
        (
            matches!(self, SymmetryMap::Reflect | SymmetryMap::ReflectRelabel),
            matches!(self, SymmetryMap::Relabel | SymmetryMap::ReflectRelabel),
        )
    }

    /// The map applied to `s`: [`State::reflect`], then [`State::relabel`],
    /// each where the map has it. Written as selects over both images, not
    /// a four-way branch: the map of successive states in the decision
    /// loop is unpredictable (the branch and the reflection's call were
    /// about 5% of a training run). The same operations, so the same bits.
    #[inline(always)]
    pub fn apply(self, s: &State, rolls: &RollSet) -> State {
        let (reflect, relabel) = self.parts();
        let m = |u: UavRel| {
            let (y, psi, roll) = (-u.y, reflect_angle(u.psi), rolls.mirror(u.roll));
            UavRel {
                x: u.x,
                y: if reflect { y } else { u.y },
                psi: if reflect { psi } else { u.psi },
                roll: if reflect { roll } else { u.roll },
            }
        };
        let (a, b) = (m(s.uav[0]), m(s.uav[1]));
        State {
            uav: if relabel { [b, a] } else { [a, b] },
            v: s.v,
        }
    }

    /// The action map; also its own inverse. Selects, as in [`Self::apply`]:
    /// the map of successive decisions is unpredictable.
    #[inline(always)]
    pub fn apply_action(self, a: JointAction, rolls: &RollSet) -> JointAction {
        let (reflect, relabel) = self.parts();
        let r = a.reflect(rolls);
        let b = if reflect { r } else { a };
        if relabel {
            b.relabel()
        } else {
            b
        }
    }
}

/// The reduction a job uses: which roll pairs and quadrant pairs are kept.
#[derive(Debug, Clone)]
pub struct Symmetries {
    pub mode: Symmetry,
    rolls: RollSet,
    /// `kept[4 * (q1 - 1) + (q2 - 1)]`.
    kept_quadrants: [bool; 16],
    roll_pairs: Vec<RollPair>,
    /// Index into `roll_pairs` by `r1 * n + r2`, or `u16::MAX`.
    roll_pair_slot: Vec<u16>,
    /// The map [`Symmetries::canonicalize`] picks, by (sign class of UAV
    /// 1, of UAV 2, roll pair): see [`sign_class`]. Whether a mapped state
    /// is canonical depends on nothing else, so one lookup replaces trying
    /// up to four maps (the policy's hot loop).
    canonical_map: Vec<SymmetryMap>,
}

/// What canonicalisation sees of a UAV's position: `x < 0`, and `y`
/// negative, positive, or neither (zero, either sign, or NaN: reflection
/// leaves those on the non-negative side, as [`quadrant`] reads them).
#[inline(always)]
fn sign_class(x: f64, y: f64) -> usize {
    // Branch-free: the signs of successive states are unpredictable.
    let (neg, pos) = ((y < 0.0) as usize, (y > 0.0) as usize);
    let yc = (1 - neg) * (2 - pos);
    (x < 0.0) as usize * 3 + yc
}

/// A position of each sign class (the inverse of [`sign_class`]).
fn class_representative(c: usize) -> (f64, f64) {
    let x = if c / 3 == 1 { -1.0 } else { 1.0 };
    let y = [-1.0, 1.0, 0.0][c % 3];
    (x, y)
}

impl Symmetries {
    pub fn new(mode: Symmetry, rolls: &RollSet) -> Self {
        let mut kept_quadrants = [false; 16];
        for (q1, q2) in kept_quadrant_pairs(mode) {
            kept_quadrants[4 * (q1 as usize - 1) + (q2 as usize - 1)] = true;
        }
        let n = rolls.len() as u8;
        let roll_pairs: Vec<RollPair> = (0..n)
            .flat_map(|r1| (0..n).map(move |r2| RollPair([r1, r2])))
            .filter(|rp| mode != Symmetry::Paper || rp.0[0] >= rp.0[1])
            .collect();
        let mut roll_pair_slot = vec![u16::MAX; (n as usize) * (n as usize)];
        for (i, rp) in roll_pairs.iter().enumerate() {
            roll_pair_slot[rp.0[0] as usize * n as usize + rp.0[1] as usize] = i as u16;
        }
        let mut sym = Symmetries {
            mode,
            rolls: rolls.clone(),
            kept_quadrants,
            roll_pairs,
            roll_pair_slot,
            canonical_map: Vec::new(),
        };
        // Tabulate the search on one representative of every class.
        let nr = n as usize;
        let mut table = Vec::with_capacity(36 * nr * nr);
        for c1 in 0..6 {
            for c2 in 0..6 {
                for r1 in 0..n {
                    for r2 in 0..n {
                        let (x1, y1) = class_representative(c1);
                        let (x2, y2) = class_representative(c2);
                        let u = |x, y, roll| crate::model::state::UavRel { x, y, psi: 0.0, roll };
                        let s = State {
                            uav: [u(x1, y1, r1), u(x2, y2, r2)],
                            v: 8.0,
                        };
                        table.push(sym.canonicalize_search(&s).1);
                    }
                }
            }
        }
        sym.canonical_map = table;
        sym
    }

    /// The roll pairs trained (paper: `r1 >= r2`; otherwise all).
    pub fn roll_pairs(&self) -> &[RollPair] {
        &self.roll_pairs
    }

    /// Dense index of a kept roll pair (`None` also for a roll off the set:
    /// a state from outside, which is not the training's to refuse here).
    #[inline(always)]
    pub fn roll_pair_index(&self, rp: RollPair) -> Option<usize> {
        let i = self.pair_offset(rp).map_or(u16::MAX, |o| self.roll_pair_slot[o]);
        (i != u16::MAX).then_some(i as usize)
    }

    /// `r1 * n + r2` for a pair of rolls in the set, the place of a roll
    /// pair in the per-pair tables (an index off the set would alias
    /// another pair's entry).
    #[inline(always)]
    fn pair_offset(&self, rp: RollPair) -> Option<usize> {
        let [r1, r2] = rp.0.map(usize::from);
        let n = self.rolls.len();
        (r1 < n && r2 < n).then_some(r1 * n + r2)
    }

    #[inline(always)]
    fn is_canonical(&self, s: &State) -> bool {
        let q1 = quadrant(s.uav[0].x, s.uav[0].y);
        let q2 = quadrant(s.uav[1].x, s.uav[1].y);
        self.kept_quadrants[4 * (q1 as usize - 1) + (q2 as usize - 1)]
            && self.roll_pair_index(s.roll_pair()).is_some()
    }

    /// The canonical representative of `s` and the map that produced it.
    /// `None` mode keeps everything: the identity.
    /// The canonical representative of `s` and the map that gives it
    /// (applied to `s`): the first of the mode's maps whose image has a
    /// kept quadrant pair and a kept roll pair.
    #[inline(always)]
    pub fn canonicalize(&self, s: &State) -> (State, SymmetryMap) {
        if self.mode == Symmetry::None {
            return (*s, SymmetryMap::Identity);
        }
        let nr = self.rolls.len();
        let [a, b] = s.uav;
        // A roll outside the set: no map can make it canonical.
        let Some(pair) = self.pair_offset(s.roll_pair()) else {
            return (*s, SymmetryMap::Identity);
        };
        let i = (sign_class(a.x, a.y) * 6 + sign_class(b.x, b.y)) * nr * nr + pair;
        match self.canonical_map.get(i) {
            Some(&g) => (g.apply(s, &self.rolls), g),
            None => (*s, SymmetryMap::Identity),
        }
    }

    /// [`Self::canonicalize`] by trying the maps in order (builds the table,
    /// and is what the tests compare the table against).
    fn canonicalize_search(&self, s: &State) -> (State, SymmetryMap) {
        let allowed: &[SymmetryMap] = match self.mode {
            Symmetry::None => return (*s, SymmetryMap::Identity),
            Symmetry::Exact => &SymmetryMap::ORDER[..2],
            Symmetry::Paper => &SymmetryMap::ORDER,
        };
        for &g in allowed {
            let t = g.apply(s, &self.rolls);
            if self.is_canonical(&t) {
                return (t, g);
            }
        }
        // Unreachable by construction (every orbit meets the kept set; see
        // tests), but a total function is safer than a panic in a controller.
        (*s, SymmetryMap::Identity)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::state::test_support::{arb_state, rolls};
    use proptest::prelude::*;

    #[test]
    fn paper_mode_keeps_fifteen_roll_pairs() {
        let s = Symmetries::new(Symmetry::Paper, &rolls());
        assert_eq!(s.roll_pairs().len(), 15);
        assert_eq!(Symmetries::new(Symmetry::Exact, &rolls()).roll_pairs().len(), 25);
        assert_eq!(Symmetries::new(Symmetry::None, &rolls()).roll_pairs().len(), 25);
    }

    /// The tabulated map is the searched one, on random states and on
    /// positions on the axes (either zero, NaN).
    #[test]
    fn table_lookup_equals_search() {
        let rs = rolls();
        let coords = [-3.0, -0.0, 0.0, 2.0, f64::NAN];
        for mode in [Symmetry::Paper, Symmetry::Exact, Symmetry::None] {
            let sym = Symmetries::new(mode, &rs);
            for &x1 in &coords {
                for &y1 in &coords {
                    for &x2 in &coords {
                        for &y2 in &coords {
                            for r1 in 0..rs.len() as u8 {
                                for r2 in 0..rs.len() as u8 {
                                    let u = |x, y, roll| crate::model::state::UavRel { x, y, psi: 0.5, roll };
                                    let s = State {
                                        uav: [u(x1, y1, r1), u(x2, y2, r2)],
                                        v: 6.0,
                                    };
                                    let (a, ga) = sym.canonicalize(&s);
                                    let (b, gb) = sym.canonicalize_search(&s);
                                    assert_eq!(ga, gb, "{s:?} in {mode:?}");
                                    assert_eq!(format!("{a:?}"), format!("{b:?}"));
                                }
                            }
                        }
                    }
                }
            }
        }
    }

    /// The four maps by composition: what `apply`'s selects must equal.
    fn composed(g: SymmetryMap, s: &State, rs: &RollSet) -> State {
        match g {
            SymmetryMap::Identity => *s,
            SymmetryMap::Reflect => s.reflect(rs),
            SymmetryMap::Relabel => s.relabel(),
            SymmetryMap::ReflectRelabel => s.reflect(rs).relabel(),
        }
    }

    /// Bit for bit, NaN and signed zeros included (`==` on states would
    /// pass -0.0 for 0.0 and fail NaN).
    fn bits(s: &State) -> Vec<u64> {
        let mut v = vec![s.v.to_bits()];
        for u in s.uav {
            v.extend([u.x.to_bits(), u.y.to_bits(), u.psi.to_bits(), u.roll as u64]);
        }
        v
    }

    #[test]
    fn apply_is_the_composition_on_edge_values() {
        let rs = rolls();
        let pi = std::f64::consts::PI;
        let edges = [0.0, -0.0, pi, -pi, f64::NAN, f64::INFINITY, -1e-300];
        for &e in &edges {
            let u = |roll| UavRel {
                x: e,
                y: e,
                psi: e,
                roll,
            };
            let s = State {
                uav: [u(0), u(4)],
                v: e,
            };
            for g in SymmetryMap::ORDER {
                assert_eq!(bits(&g.apply(&s, &rs)), bits(&composed(g, &s, &rs)), "{g:?} {e}");
            }
        }
    }

    #[test]
    fn action_map_is_the_composition_of_reflection_and_relabelling() {
        let rs = rolls();
        for u1 in 0..5 {
            for u2 in 0..5 {
                let a = JointAction([u1, u2]);
                for g in SymmetryMap::ORDER {
                    let want = match g {
                        SymmetryMap::Identity => a,
                        SymmetryMap::Reflect => a.reflect(&rs),
                        SymmetryMap::Relabel => a.relabel(),
                        SymmetryMap::ReflectRelabel => a.reflect(&rs).relabel(),
                    };
                    assert_eq!(g.apply_action(a, &rs), want, "{g:?} {a:?}");
                    assert_eq!(g.apply_action(want, &rs), a, "{g:?} is its own inverse");
                }
            }
        }
    }

    proptest! {
        #[test]
        fn apply_is_the_composition(s in arb_state()) {
            let rs = rolls();
            for g in SymmetryMap::ORDER {
                prop_assert_eq!(bits(&g.apply(&s, &rs)), bits(&composed(g, &s, &rs)));
            }
        }

        #[test]
        fn table_equals_search_on_random_states(s in arb_state()) {
            let rs = rolls();
            for mode in [Symmetry::Paper, Symmetry::Exact, Symmetry::None] {
                let sym = Symmetries::new(mode, &rs);
                prop_assert_eq!(sym.canonicalize(&s), sym.canonicalize_search(&s));
            }
        }

        #[test]
        fn canonical_form_is_canonical_and_maps_back(s in arb_state()) {
            let rs = rolls();
            for mode in [Symmetry::Paper, Symmetry::Exact, Symmetry::None] {
                let sym = Symmetries::new(mode, &rs);
                let (c, g) = sym.canonicalize(&s);
                prop_assert!(sym.is_canonical(&c) || mode == Symmetry::None);
                // Each map is an involution: applying it again restores s.
                prop_assert_eq!(g.apply(&c, &rs), s);
                // Canonicalising a canonical state changes nothing.
                prop_assert_eq!(sym.canonicalize(&c), (c, SymmetryMap::Identity));
                if mode == Symmetry::Exact {
                    prop_assert!(matches!(g, SymmetryMap::Identity | SymmetryMap::Reflect));
                }
                let a = JointAction([s.uav[0].roll, s.uav[1].roll]);
                prop_assert_eq!(g.apply_action(g.apply_action(a, &rs), &rs), a);
            }
        }
    }
}
