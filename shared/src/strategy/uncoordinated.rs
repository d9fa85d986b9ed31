//! The uncoordinated policy flown in closed loop: each UAV its own.

use crate::model::roll::RollIndex;
use crate::model::state::{JointAction, State, UavRel};
use crate::strategy::Strategy;
use crate::uncoordinated::{GridSpec, UncoordinatedPolicy};

/// Each UAV applies its own altitude's `pi_0` at the grid point nearest its
/// own part of the state (position, heading, roll, shared target speed).
pub struct UncoordinatedStrategy {
    grid: GridSpec,
    actions: [Vec<u8>; 2],
    name: String,
}

impl UncoordinatedStrategy {
    pub fn new(p: &UncoordinatedPolicy) -> Self {
        Self::from_actions(
            p.grid.clone(),
            [p.altitudes[0].actions.clone(), p.altitudes[1].actions.clone()],
        )
    }

    /// The strategy of a grid and its `pi_0` tables alone (a deployment
    /// bundle carries no values).
    pub fn from_actions(grid: GridSpec, actions: [Vec<u8>; 2]) -> Self {
        UncoordinatedStrategy {
            grid,
            actions,
            name: "uncoordinated".to_string(),
        }
    }

    /// The same strategy reported under `name` (several baselines in one
    /// evaluation need distinct names).
    pub fn named(mut self, name: String) -> Self {
        self.name = name;
        self
    }

    /// UAV `j`'s setpoint; holds the roll for a roll outside the grid's set.
    pub fn decide_uav(&self, j: usize, u: &UavRel, v: f64) -> RollIndex {
        self.grid
            .nearest(u, v)
            .and_then(|i| self.actions[j].get(i).copied())
            .unwrap_or(u.roll)
    }
}

impl Strategy for UncoordinatedStrategy {
    fn name(&self) -> &str {
        &self.name
    }

    fn decide(&self, s: &State, _run: u64, _step: usize) -> JointAction {
        JointAction([
            self.decide_uav(0, &s.uav[0], s.v),
            self.decide_uav(1, &s.uav[1], s.v),
        ])
    }
    /// Positions beyond the grid's half-width (there the nearest grid
    /// point is on its edge); speeds beyond the grid's span.
    fn outside_domain(&self, s: &State) -> u8 {
        let half = self.grid.half() as f64 * self.grid.position_step;
        let (v_lo, v_hi) = (
            self.grid.v_min,
            self.grid.v_min + (self.grid.speeds - 1) as f64 * self.grid.speed_step,
        );
        let mut bits = 0;
        for (j, u) in s.uav.iter().enumerate() {
            bits |= u8::from(u.x.abs() > half) << (2 * j);
            bits |= u8::from(u.y.abs() > half) << (2 * j + 1);
        }
        bits | (u8::from(s.v < v_lo || s.v > v_hi) << 4)
    }
}
