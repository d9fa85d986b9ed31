//! The run-time controller of every deployment kind: a fitted `Q_0`, the
//! decoupled policy, or rollout on either under a decision budget.

use super::bundle::{Bundle, BundleBase, DecoupledActions};
use crate::model::kernel::TransitionKernel;
use crate::model::roll::RollSet;
use crate::model::state::{JointAction, State};
use crate::rmc::policy::{Controller, DeployedPolicy, OutOfDomain, PolicyError};
use crate::strategy::rollout::{Rollout, RolloutParams};
use crate::strategy::uncoordinated::UncoordinatedStrategy;
use crate::strategy::Strategy;
use crate::uncoordinated::GridSpec;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Duration;

/// The run id of a deployed rollout's futures: decision `seq` draws from
/// the stream keyed `(seed, run DEPLOY_RUN, step seq)`, so a logged
/// decision replays from its sequence number and its futures count.
pub const DEPLOY_RUN: u64 = 0;

enum Base {
    Fitted(Box<Controller>),
    Decoupled {
        strategy: Box<UncoordinatedStrategy>,
        grid: Box<GridSpec>,
    },
}

impl Base {
    fn as_strategy(&self) -> &dyn Strategy {
        match self {
            Base::Fitted(c) => c.as_ref(),
            Base::Decoupled { strategy, .. } => strategy.as_ref(),
        }
    }
}

struct RolloutPart {
    kernel: TransitionKernel,
    params: RolloutParams,
    /// The anytime loop's round-time estimate, carried across decisions.
    round_ns: AtomicU64,
}

/// One decision and what it was made from.
#[derive(Debug, Clone, PartialEq)]
pub struct DeployedDecision {
    pub action: JointAction,
    /// The base policy's action (the action itself for a base kind).
    pub base_action: JointAction,
    /// Fitted: second-best minus best `Q_0`, m^2.
    pub q_margin: Option<f64>,
    /// Rollout: futures scored per action (what the decision replays from).
    pub futures: Option<usize>,
    /// Rollout: the best action's estimated gain over the base action and
    /// its standard error, m^2 (0 when the base action is the best).
    pub gain: Option<(f64, f64)>,
    /// Rollout: time spent scoring.
    pub elapsed: Option<Duration>,
}

/// The controller a deployment file flies.
pub struct Deployed {
    kind: String,
    rolls: RollSet,
    base: Base,
    rollout: Option<RolloutPart>,
}

impl Deployed {
    /// A `.tdp`'s controller (`Q_0` alone).
    pub fn from_policy(d: &DeployedPolicy) -> Result<Self, PolicyError> {
        let c = Controller::from_deployed(d)?;
        Ok(Deployed {
            kind: "fitted".into(),
            rolls: c.rolls().clone(),
            base: Base::Fitted(Box::new(c)),
            rollout: None,
        })
    }

    pub fn from_bundle(b: &Bundle) -> Result<Self, PolicyError> {
        let (base, rolls) = match &b.base {
            BundleBase::Fitted(d) => {
                let c = Controller::from_deployed(d)?;
                let rolls = c.rolls().clone();
                (Base::Fitted(Box::new(c)), rolls)
            }
            BundleBase::Decoupled(DecoupledActions { grid, actions }) => (
                Base::Decoupled {
                    strategy: Box::new(UncoordinatedStrategy::from_actions(grid.clone(), actions.clone())),
                    grid: Box::new(grid.clone()),
                },
                RollSet::new(&grid.roll_deg),
            ),
        };
        Ok(Deployed {
            kind: b.kind(),
            rolls,
            base,
            rollout: b.rollout.as_ref().map(|r| RolloutPart {
                kernel: TransitionKernel::new(&b.config, &r.library),
                params: r.params,
                round_ns: AtomicU64::new(0),
            }),
        })
    }

    /// `fitted`, `decoupled`, `rollout(fitted)` or `rollout(decoupled)`.
    pub fn kind(&self) -> &str {
        &self.kind
    }

    pub fn rolls(&self) -> &RollSet {
        &self.rolls
    }

    /// `Q_0(z, u)` of every allowed joint action of a fitted base
    /// (diagnostics); empty for the decoupled one.
    pub fn action_values(&self, s: &State) -> Vec<(JointAction, f64)> {
        match &self.base {
            Base::Fitted(c) => c.action_values(s),
            Base::Decoupled { .. } => Vec::new(),
        }
    }

    /// Rollout's parameters, for a rollout controller.
    pub fn rollout_params(&self) -> Option<&RolloutParams> {
        self.rollout.as_ref().map(|r| &r.params)
    }

    /// The coordinates of `s` outside the base policy's domain (its cells'
    /// hull, or the decoupled grid), in the caller's frame: the base
    /// clamps them (the nearest grid point is on the edge). Rollout
    /// simulates from any state, but its base decides inside its futures.
    pub fn out_of_domain(&self, s: &State) -> Vec<OutOfDomain> {
        match &self.base {
            Base::Fitted(c) => c.out_of_domain(s),
            Base::Decoupled { grid, .. } => {
                let half = grid.half() as f64 * grid.position_step;
                let v_hi = grid.v_min + (grid.speeds - 1) as f64 * grid.speed_step;
                let mut out = Vec::new();
                let mut check = |field, value: f64, lo: f64, hi: f64| {
                    if value < lo || value > hi {
                        out.push(OutOfDomain {
                            field,
                            value,
                            lo,
                            hi,
                            clamped: value.clamp(lo, hi),
                        });
                    }
                };
                check("x1", s.uav[0].x, -half, half);
                check("y1", s.uav[0].y, -half, half);
                check("x2", s.uav[1].x, -half, half);
                check("y2", s.uav[1].y, -half, half);
                check("v", s.v, grid.v_min, v_hi);
                out
            }
        }
    }

    /// Decision `seq` at `s`; rollout scores futures until `budget` would
    /// be overrun (all `N` without one).
    pub fn decide(&self, s: &State, seq: u64, budget: Option<Duration>) -> DeployedDecision {
        self.decide_inner(s, seq, Err(budget))
    }

    /// Decision `seq` at `s` from `futures` scored futures per action (a
    /// rollout's logged count; ignored by the base kinds): the same bits
    /// as the budgeted decision that reached that count.
    pub fn replay(&self, s: &State, seq: u64, futures: usize) -> DeployedDecision {
        self.decide_inner(s, seq, Ok(futures))
    }

    fn decide_inner(&self, s: &State, seq: u64, how: Result<usize, Option<Duration>>) -> DeployedDecision {
        let base = self.base.as_strategy();
        let Some(r) = &self.rollout else {
            let action = base.decide(s, DEPLOY_RUN, seq as usize);
            let q_margin = match &self.base {
                Base::Fitted(c) => {
                    let mut q: Vec<f64> = c.action_values(s).iter().map(|x| x.1).collect();
                    q.sort_by(f64::total_cmp);
                    (q.len() >= 2).then(|| q[1] - q[0])
                }
                Base::Decoupled { .. } => None,
            };
            return DeployedDecision {
                action,
                base_action: action,
                q_margin,
                futures: None,
                gain: None,
                elapsed: None,
            };
        };
        // A `Rollout` borrows its kernel and base: built per decision (a
        // name and the carried round estimate), never self-referential.
        let Ok(ro) =
            Rollout::with_round_estimate(&r.kernel, base, r.params, r.round_ns.load(Ordering::Relaxed))
        else {
            // Cannot happen: the bundle's parameters were validated on load.
            let action = base.decide(s, DEPLOY_RUN, seq as usize);
            return DeployedDecision {
                action,
                base_action: action,
                q_margin: None,
                futures: Some(0),
                gain: None,
                elapsed: None,
            };
        };
        let step = seq as usize;
        let d = match how {
            Ok(futures) => ro.decide_with_futures(s, DEPLOY_RUN, step, futures),
            Err(budget) => {
                let d = ro.decide_anytime(s, DEPLOY_RUN, step, budget);
                r.round_ns.store(ro.round_estimate(), Ordering::Relaxed);
                d
            }
        };
        DeployedDecision {
            action: d.decision.action,
            base_action: d.decision.base,
            q_margin: None,
            futures: Some(d.futures),
            gain: Some((d.decision.gain, d.decision.gain_se)),
            elapsed: Some(d.elapsed),
        }
    }
}
