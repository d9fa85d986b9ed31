//! Target-centric state (SPEC 3) and the symmetry maps of SPEC 6.

use crate::model::roll::{RollIndex, RollSet};
use crate::model::target::TargetState;
use crate::model::uav::UavPose;
use crate::num::trig::sin_cos;
use crate::num::trig::wrap_angle;

/// One UAV relative to the target, in the target's frame (x forward along
/// the target's heading, y to its left), with relative heading and roll state.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct UavRel {
    pub x: f64,
    pub y: f64,
    /// `psir = wrap(psi_uav - psi_target)` in [-pi, pi).
    pub psi: f64,
    pub roll: RollIndex,
}

/// The full state `z = (rel_1, psir_1, r_1, rel_2, psir_2, r_2, v)`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct State {
    pub uav: [UavRel; 2],
    /// Target speed, m/s.
    pub v: f64,
}

/// A joint action `(u1, u2) ∈ U(r1) x U(r2)` (serialised as the two roll
/// indices).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, serde::Serialize, serde::Deserialize)]
pub struct JointAction(pub [RollIndex; 2]);

/// A roll pair `(r1, r2)`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct RollPair(pub [RollIndex; 2]);

impl UavRel {
    /// The UAV pose relative to a target state given in the same frame.
    pub fn from_world(p: &UavPose, t: &TargetState) -> Self {
        let (s, c) = sin_cos(t.psi);
        let (dx, dy) = (p.x - t.x, p.y - t.y);
        UavRel {
            x: c * dx + s * dy,
            y: -s * dx + c * dy,
            psi: wrap_angle(p.psi - t.psi),
            roll: p.roll,
        }
    }

    /// The world pose of this relative state for a target state.
    pub fn to_world(&self, t: &TargetState) -> UavPose {
        let (s, c) = sin_cos(t.psi);
        UavPose {
            x: t.x + c * self.x - s * self.y,
            y: t.y + s * self.x + c * self.y,
            psi: wrap_angle(self.psi + t.psi),
            roll: self.roll,
        }
    }

    /// Planar distance `rho_j`.
    pub fn range(&self) -> f64 {
        self.x.hypot(self.y)
    }
}

impl State {
    pub fn from_world(uavs: &[UavPose; 2], t: &TargetState) -> Self {
        State {
            uav: [UavRel::from_world(&uavs[0], t), UavRel::from_world(&uavs[1], t)],
            v: t.v,
        }
    }

    /// The continuous part `chi = (x1, y1, psir1, x2, y2, psir2, v)`.
    pub fn chi(&self) -> [f64; 7] {
        let [a, b] = self.uav;
        [a.x, a.y, a.psi, b.x, b.y, b.psi, self.v]
    }

    pub fn roll_pair(&self) -> RollPair {
        RollPair([self.uav[0].roll, self.uav[1].roll])
    }

    /// Reflection about the target's x-axis: `y -> -y`, `psir -> -psir`,
    /// `r -> -r` for both UAVs. Exact symmetry of the problem.
    pub fn reflect(&self, rolls: &RollSet) -> Self {
        let m = |u: UavRel| UavRel {
            x: u.x,
            y: -u.y,
            psi: reflect_angle(u.psi),
            roll: rolls.mirror(u.roll),
        };
        State {
            uav: [m(self.uav[0]), m(self.uav[1])],
            v: self.v,
        }
    }

    /// Swap the UAVs' labels (approximate symmetry: altitudes differ).
    pub fn relabel(&self) -> Self {
        State {
            uav: [self.uav[1], self.uav[0]],
            v: self.v,
        }
    }

    /// Separation angle `gamma` between `rel_1` and `rel_2`, in [0, pi].
    pub fn separation(&self) -> f64 {
        let [a, b] = self.uav;
        let cross = a.x * b.y - a.y * b.x;
        let dot = a.x * b.x + a.y * b.y;
        crate::num::trig::atan2(cross.abs(), dot)
    }
}

/// `-psi` kept in [-pi, pi): wrap sends -(-pi) = pi back to -pi, so the
/// map is an involution on the half-open interval.
///
/// A wrapped angle's negation is already in range except at `pi`, and
/// `wrap_angle` returns an angle in [-pi, pi) unchanged bit for bit, so
/// the common case skips it: a branch, not a select (the wrap was 5% of
/// the decision loop, which reflects both UAVs of every state).
#[inline(always)]
pub fn reflect_angle(psi: f64) -> f64 {
    let r = -psi;
    if (-std::f64::consts::PI..std::f64::consts::PI).contains(&r) {
        r
    } else {
        wrap_cold(r)
    }
}

#[cold]
#[inline(never)]
fn wrap_cold(r: f64) -> f64 {
    wrap_angle(r)
}

impl JointAction {
    pub fn reflect(&self, rolls: &RollSet) -> Self {
        JointAction([rolls.mirror(self.0[0]), rolls.mirror(self.0[1])])
    }

    pub fn relabel(&self) -> Self {
        JointAction([self.0[1], self.0[0]])
    }

    /// Every joint action allowed from a roll pair, in (u1, u2) order.
    pub fn allowed(rolls: &RollSet, r: RollPair) -> Vec<JointAction> {
        rolls
            .allowed(r.0[0])
            .flat_map(|u1| rolls.allowed(r.0[1]).map(move |u2| JointAction([u1, u2])))
            .collect()
    }
}

/// Generators shared by the property tests of the state-space modules.
#[cfg(test)]
pub(crate) mod test_support {
    use super::*;
    use proptest::prelude::*;

    /// The paper's roll set.
    pub fn rolls() -> RollSet {
        RollSet::new(&[-30.0, -15.0, 0.0, 15.0, 30.0])
    }

    /// Any state within 300 m of the target, any headings and rolls.
    pub fn arb_state() -> impl Strategy<Value = State> {
        let u = (
            -300.0f64..300.0,
            -300.0f64..300.0,
            -std::f64::consts::PI..std::f64::consts::PI,
            0u8..5,
        )
            .prop_map(|(x, y, psi, roll)| UavRel { x, y, psi, roll });
        (u.clone(), u, 4.5f64..12.5).prop_map(|(a, b, v)| State { uav: [a, b], v })
    }
}

#[cfg(test)]
mod tests {
    use super::test_support::{arb_state, rolls};
    use super::*;
    use crate::model::config::Config;
    use crate::model::gec::Gec;
    use proptest::prelude::*;

    #[test]
    fn joint_actions_per_roll_pair() {
        let rs = rolls();
        assert_eq!(JointAction::allowed(&rs, RollPair([2, 2])).len(), 9);
        assert_eq!(JointAction::allowed(&rs, RollPair([0, 4])).len(), 4);
        // SPEC: 15 pairs with r1 >= r2 have 102 joint actions together.
        let total: usize = (0..5u8)
            .flat_map(|a| (0..=a).map(move |b| RollPair([a, b])))
            .map(|p| JointAction::allowed(&rs, p).len())
            .sum();
        assert_eq!(total, 102);
    }

    #[test]
    fn reflect_angle_edge() {
        let pi = std::f64::consts::PI;
        assert_eq!(reflect_angle(-pi), -pi);
        assert_eq!(reflect_angle(reflect_angle(0.3)), 0.3);
    }

    /// The in-range shortcut is `wrap_angle(-psi)` bit for bit: at the
    /// ends of the interval, +-0, beyond it, non-finite, and at random.
    #[test]
    fn reflect_angle_is_the_wrapped_negation_bit_for_bit() {
        use std::f64::consts::{PI, TAU};
        let mut xs = vec![
            0.0,
            -0.0,
            PI,
            -PI,
            TAU,
            -TAU,
            3.0 * PI,
            f64::INFINITY,
            f64::NEG_INFINITY,
            f64::NAN,
        ];
        for &e in &[PI, -PI] {
            let mut up = e;
            let mut down = e;
            for _ in 0..4 {
                up = f64::from_bits(up.to_bits() + 1);
                down = f64::from_bits(down.to_bits() - 1);
                xs.extend([up, down]);
            }
        }
        let mut rng = crate::num::rng::Stream::new(9, crate::num::rng::Purpose::Test, &[]);
        xs.extend((0..20_000).map(|_| rng.uniform_in(-20.0, 20.0)));
        for x in xs {
            let (a, b) = (reflect_angle(x), wrap_angle(-x));
            // NaN in, NaN out (its sign bit is not specified by arithmetic).
            assert!(a.to_bits() == b.to_bits() || (a.is_nan() && b.is_nan()), "{x:e}");
        }
    }

    proptest! {
        #[test]
        fn maps_are_involutions_and_preserve_cost(s in arb_state()) {
            let rs = rolls();
            prop_assert_eq!(s.reflect(&rs).reflect(&rs), s);
            prop_assert_eq!(s.relabel().relabel(), s);
            let g = Gec::new(&Config::preset("paper").unwrap());
            let [a, b] = s.uav;
            let r = s.reflect(&rs);
            prop_assert_eq!(
                g.fused_trace(a.x, a.y, b.x, b.y),
                g.fused_trace(r.uav[0].x, r.uav[0].y, r.uav[1].x, r.uav[1].y)
            );
            let ja = JointAction([a.roll, b.roll]);
            prop_assert_eq!(ja.reflect(&rs).reflect(&rs), ja);
        }

        #[test]
        fn world_roundtrip(s in arb_state(), tx in -1e3f64..1e3, ty in -1e3f64..1e3, tpsi in -3.0f64..3.0) {
            let t = TargetState { x: tx, y: ty, psi: tpsi, v: s.v };
            let w = [s.uav[0].to_world(&t), s.uav[1].to_world(&t)];
            let back = State::from_world(&w, &t);
            for j in 0..2 {
                prop_assert!((back.uav[j].x - s.uav[j].x).abs() < 1e-9);
                prop_assert!((back.uav[j].y - s.uav[j].y).abs() < 1e-9);
                let dpsi = wrap_angle(back.uav[j].psi - s.uav[j].psi);
                prop_assert!(dpsi.abs() < 1e-9);
            }
        }
    }
}
