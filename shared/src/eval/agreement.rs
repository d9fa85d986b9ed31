//! The fast diagnostic of policy iteration (SPEC 7.2): on a few thousand
//! states of a candidate policy's own closed loop, how often its action is
//! the one rollout on a base policy picks (threshold 0), and how much
//! rollout's own scores say it loses where it is not.
//!
//! Why it separates fit error from method error: one policy-iteration step
//! with exact fits *is* rollout with threshold 0, so a fitted `Q^pi` that
//! disagrees with rollout on the states it visits has a fit problem, not a
//! method problem. It costs `states x |U| x N x H` transitions (seconds),
//! against minutes for an evaluation, so it screens variants first.
//!
//! Rollout's argmin is itself a noisy estimate (N futures), so a perfect
//! candidate would not agree everywhere, and its regret measured against
//! the same scores is biased up. The report therefore also scores an
//! independent *replica* of rollout (same base, other futures) against the
//! first: its agreement and regret are the ceiling and the floor any
//! candidate can reach with these parameters.
//!
//! Streams: the candidate's runs draw from [`run_stream`]`(seed, AGREEMENT,
//! i)`, their own family (never the steady state's or the transient's);
//! rollout's futures are keyed by the run index plus [`AGREEMENT_RUN_OFFSET`]
//! (the replica's by [`REPLICA_RUN_OFFSET`]), so none shares a draw with an
//! evaluation's rollout.

use super::protocol::EvalError;
use crate::model::config::Config;
use crate::model::kernel::TransitionKernel;
use crate::model::state::{JointAction, State};
use crate::strategy::closed_loop::{initial_condition, run_closed_loop, run_stream};
use crate::strategy::rollout::{Rollout, RolloutDecision, RolloutParams};
use crate::strategy::Strategy;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

/// Experiment id of the diagnostic's closed-loop runs.
pub const AGREEMENT: u64 = 2;
/// Added to a run's index when rollout's futures are keyed.
pub const AGREEMENT_RUN_OFFSET: u64 = 2 << 40;
/// Added to a run's index for the replica's futures.
pub const REPLICA_RUN_OFFSET: u64 = 3 << 40;

/// What the diagnostic runs.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AgreementPlan {
    pub seed: u64,
    /// Closed-loop runs of the candidate.
    pub runs: usize,
    /// Decisions before the first recorded state (the closed loop forgets
    /// its initial condition).
    pub warmup: usize,
    /// Decisions between two recorded states of a run.
    pub every: usize,
    /// States recorded per run.
    pub per_run: usize,
    /// Rollout's futures per action, `N`.
    pub futures: usize,
    /// Rollout's periods per future, `H`.
    pub horizon: usize,
}

impl AgreementPlan {
    /// 200 runs x 10 states, 10 decisions apart after the config's
    /// warm-up; rollout at N 32, H 10 (the evaluation's rollout).
    pub fn from_config(cfg: &Config) -> Self {
        AgreementPlan {
            seed: cfg.seed,
            runs: 200,
            warmup: cfg.evaluation.warmup,
            every: 10,
            per_run: 10,
            futures: 32,
            horizon: 10,
        }
    }

    pub fn validate(&self) -> Result<(), EvalError> {
        let bad = |field: &'static str, rule: &str| {
            Err(EvalError::Invalid {
                field,
                rule: rule.to_string(),
            })
        };
        if self.runs < 2 {
            return bad("runs", "at least 2 (a standard error over runs needs two)");
        }
        if self.every == 0 {
            return bad("every", "at least 1 decision between recorded states");
        }
        if self.per_run == 0 {
            return bad("per_run", "at least 1 state per run");
        }
        if self.futures < 2 {
            return bad("futures", "at least 2");
        }
        if self.horizon == 0 {
            return bad("horizon", "at least 1 period");
        }
        Ok(())
    }

    /// The decision times at which states are recorded.
    pub fn decision_steps(&self) -> impl Iterator<Item = usize> + '_ {
        (0..self.per_run).map(|j| self.warmup + j * self.every)
    }

    /// Rollout's parameters: the plan's N, H and seed, threshold 0.
    pub(crate) fn rollout(&self) -> RolloutParams {
        RolloutParams {
            futures: self.futures,
            horizon: self.horizon,
            threshold: 0.0,
            seed: self.seed,
        }
    }
}

/// One recorded state's verdicts. Regrets are rollout's score of an action
/// minus its best score, per period of the future (m^2).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StateVerdict {
    pub run: u64,
    pub step: usize,
    pub candidate: JointAction,
    pub base: JointAction,
    /// Rollout's argmin (threshold 0).
    pub best: JointAction,
    /// The replica's argmin.
    pub replica: JointAction,
    pub regret_candidate: f64,
    pub regret_base: f64,
    pub regret_replica: f64,
}

/// A mean over the states and its standard error over runs (states of one
/// run are correlated; the runs are independent).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct MeanSe {
    pub mean: f64,
    pub se: f64,
}

/// How one policy's actions compare with rollout's.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Verdicts {
    pub name: String,
    /// Share of states where its action is rollout's argmin.
    pub agreement: MeanSe,
    /// Mean regret over all states, m^2 per period.
    pub regret: MeanSe,
    /// Mean regret over the states where it disagrees (NaN if none).
    pub regret_when_wrong: f64,
}

/// The diagnostic's numbers.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AgreementReport {
    pub plan: AgreementPlan,
    pub candidate: Verdicts,
    pub base: Verdicts,
    /// An independent rollout of the same base: the noise floor.
    pub replica: Verdicts,
    /// `1 - regret(candidate) / regret(base)`: the share of rollout's
    /// one-step improvement over its base that the candidate keeps, by
    /// rollout's own scores (1 for rollout itself up to noise; 0 for the
    /// base).
    pub gain_kept: f64,
    pub states: usize,
    /// Transitions simulated by the two rollouts.
    pub transitions: u64,
    /// Every state's verdicts, in run then step order.
    pub verdicts: Vec<StateVerdict>,
}

/// Runs the diagnostic: `candidate` flies `plan.runs` closed loops, and at
/// each recorded state rollout on `base` (and its replica) scores every
/// allowed action. `progress(n)` is told of every finished run.
pub fn agreement(
    cfg: &Config,
    kernel: &TransitionKernel,
    candidate: &dyn Strategy,
    base: &dyn Strategy,
    plan: &AgreementPlan,
    progress: &(dyn Fn(u64) + Sync),
) -> Result<AgreementReport, EvalError> {
    plan.validate()?;
    let rollout = Rollout::new(kernel, base, plan.rollout()).map_err(|e| EvalError::Invalid {
        field: "rollout",
        rule: e.to_string(),
    })?;
    let wanted: Vec<usize> = plan.decision_steps().collect();
    let last = wanted.last().copied().unwrap_or(0);
    let per_run: Vec<(Vec<StateVerdict>, u64)> = (0..plan.runs as u64)
        .into_par_iter()
        .map(|run| {
            let mut rng = run_stream(plan.seed, AGREEMENT, run);
            let s0 = initial_condition(cfg, &kernel.uav.rolls, &mut rng);
            // The state at decision time d is the one after step d - 1; the
            // action the closed loop applied there (after its own check of
            // U(r)) is step d's.
            let mut states: Vec<(usize, State)> = Vec::with_capacity(wanted.len());
            let mut actions: Vec<JointAction> = Vec::with_capacity(wanted.len());
            if wanted.first() == Some(&0) {
                states.push((0, s0));
            }
            run_closed_loop(kernel, candidate, &mut rng, run, s0, last + 1, None, &mut |v| {
                if wanted.binary_search(&v.step).is_ok() {
                    actions.push(v.action);
                }
                if wanted.binary_search(&(v.step + 1)).is_ok() {
                    states.push((v.step + 1, *v.state));
                }
            });
            let mut transitions = 0;
            let verdicts = states
                .iter()
                .zip(&actions)
                .map(|(&(step, s), &a)| {
                    let d = rollout.decide_full(&s, AGREEMENT_RUN_OFFSET + run, step);
                    let r = rollout.decide_full(&s, REPLICA_RUN_OFFSET + run, step);
                    transitions += 2 * (d.scores.len() * plan.futures * plan.horizon) as u64;
                    verdict(a, run, step, &d, &r, plan.horizon)
                })
                .collect();
            progress(1);
            (verdicts, transitions)
        })
        .collect();
    let transitions = per_run.iter().map(|(_, t)| t).sum();
    let runs: Vec<Vec<StateVerdict>> = per_run.into_iter().map(|(v, _)| v).collect();
    let summarise = |name: &str, pick: &dyn Fn(&StateVerdict) -> (bool, f64)| Verdicts {
        name: name.to_string(),
        agreement: over_runs(&runs, &|v| f64::from(u8::from(pick(v).0))),
        regret: over_runs(&runs, &|v| pick(v).1),
        regret_when_wrong: {
            let wrong: Vec<f64> = runs
                .iter()
                .flatten()
                .filter(|v| !pick(v).0)
                .map(|v| pick(v).1)
                .collect();
            wrong.iter().sum::<f64>() / wrong.len() as f64
        },
    };
    let c = summarise(candidate.name(), &|v| (v.candidate == v.best, v.regret_candidate));
    let b = summarise(base.name(), &|v| (v.base == v.best, v.regret_base));
    let r = summarise(&format!("replica of {}", rollout.name()), &|v| {
        (v.replica == v.best, v.regret_replica)
    });
    let gain_kept = 1.0 - c.regret.mean / b.regret.mean;
    let verdicts: Vec<StateVerdict> = runs.into_iter().flatten().collect();
    Ok(AgreementReport {
        plan: plan.clone(),
        candidate: c,
        base: b,
        replica: r,
        gain_kept,
        states: verdicts.len(),
        transitions,
        verdicts,
    })
}

/// The verdicts at one state where the candidate applied `a`: `d` is
/// rollout's decision, `r` the replica's.
fn verdict(
    a: JointAction,
    run: u64,
    step: usize,
    d: &RolloutDecision,
    r: &RolloutDecision,
    horizon: usize,
) -> StateVerdict {
    let min = d.scores.iter().map(|x| x.1).fold(f64::INFINITY, f64::min);
    let regret = |a: JointAction| {
        d.scores
            .iter()
            .find(|x| x.0 == a)
            .map_or(f64::NAN, |x| (x.1 - min) / horizon as f64)
    };
    let (best, replica) = (d.best_action(), r.best_action());
    StateVerdict {
        run,
        step,
        candidate: a,
        base: d.base,
        best,
        replica,
        regret_candidate: regret(a),
        regret_base: regret(d.base),
        regret_replica: regret(replica),
    }
}

/// Mean of `f` over all states and its standard error from the per-run
/// means (every run has the same number of states, so the mean of the run
/// means is the mean over states).
fn over_runs(runs: &[Vec<StateVerdict>], f: &dyn Fn(&StateVerdict) -> f64) -> MeanSe {
    let means: Vec<f64> = runs
        .iter()
        .filter(|r| !r.is_empty())
        .map(|r| r.iter().map(f).sum::<f64>() / r.len() as f64)
        .collect();
    let n = means.len() as f64;
    let mean = means.iter().sum::<f64>() / n;
    let var = means.iter().map(|m| (m - mean).powi(2)).sum::<f64>() / (n - 1.0).max(1.0);
    MeanSe {
        mean,
        se: (var / n).sqrt(),
    }
}
