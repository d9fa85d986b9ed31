//! Closed-loop simulation of a strategy on common random numbers (SPEC 8),
//! and the simple reference strategies (random, greedy one-step lookahead).
//!
//! Run `i` draws everything from stream `(seed, Evaluation, [i])` in the
//! kernel's fixed order, and every strategy consumes the same number of
//! draws per step, so two strategies see the same target trajectory and
//! initial condition for the same run index. A strategy's own randomness
//! (greedy lookahead, random choice) comes from separate streams.

use crate::model::config::Config;
use crate::model::gec::CostKind;
use crate::model::kernel::TransitionKernel;
use crate::model::roll::RollSet;
use crate::model::state::{JointAction, State, UavRel};
use crate::model::target::TargetState;
use crate::num::rng::{Purpose, Stream, StreamKey};
use crate::strategy::Strategy;
use rayon::prelude::*;

/// Uniform over `U(r1) x U(r2)`.
pub struct RandomStrategy {
    pub rolls: RollSet,
    pub seed: u64,
}

impl Strategy for RandomStrategy {
    fn name(&self) -> &str {
        "random"
    }
    fn decide(&self, s: &State, run: u64, step: usize) -> JointAction {
        let acts = JointAction::allowed(&self.rolls, s.roll_pair());
        let mut rng = Stream::new(self.seed, Purpose::Evaluation, &[1, run, step as u64]);
        acts[rng.below(acts.len())]
    }
}

/// One-step lookahead on the fused cost: `argmin_u E[g(z') | z, u]`,
/// estimated from `samples` draws shared by all actions (common random
/// numbers make the comparison between actions far less noisy).
pub struct GreedyStrategy<'a> {
    pub kernel: &'a TransitionKernel,
    pub samples: usize,
    pub seed: u64,
}

impl Strategy for GreedyStrategy<'_> {
    fn name(&self) -> &str {
        "greedy"
    }
    fn decide(&self, s: &State, run: u64, step: usize) -> JointAction {
        let rolls = &self.kernel.uav.rolls;
        let key = StreamKey::new(self.seed, Purpose::Evaluation, &[2, run, step as u64]);
        let mut best = (JointAction([s.uav[0].roll, s.uav[1].roll]), f64::INFINITY);
        for a in JointAction::allowed(rolls, s.roll_pair()) {
            let mut total = 0.0;
            for j in 0..self.samples as u64 {
                let mut rng = key.stream(j);
                if let Ok((_, c)) = self.kernel.step_one(s, a, &mut rng, CostKind::Plain) {
                    total += c;
                }
            }
            if total < best.1 {
                best = (a, total);
            }
        }
        best.0
    }
}

/// A steady-state initial condition: each UAV placed like a mesh point
/// (truncated-normal range, uniform bearing and heading), both rolls 0,
/// target speed uniform (SPEC 8).
pub fn initial_condition(cfg: &Config, rolls: &RollSet, rng: &mut Stream) -> State {
    let m = &cfg.mesh;
    let rho_max = m.rho_mean + m.truncation * m.rho_std;
    let mut uav = || {
        let rho = loop {
            let r = m.rho_mean + m.rho_std * rng.normal();
            if r > 0.0 && r <= rho_max {
                break r;
            }
        };
        let t = rng.uniform_in(-std::f64::consts::PI, std::f64::consts::PI);
        let (st, ct) = crate::num::trig::sin_cos(t);
        UavRel {
            x: rho * ct,
            y: rho * st,
            psi: rng.uniform_in(-std::f64::consts::PI, std::f64::consts::PI),
            roll: rolls.zero(),
        }
    };
    let a = uav();
    let b = uav();
    State {
        uav: [a, b],
        v: rng.uniform_in(cfg.target.v_min, cfg.target.v_max),
    }
}

/// Per-run results of a closed-loop simulation.
#[derive(Debug, Clone, PartialEq)]
pub struct RunResult {
    /// Mean plain cost over steps `warmup+1..=steps`.
    pub mean_cost: f64,
    /// Plain cost after each step (length `steps`).
    pub costs: Vec<f64>,
}

/// What a closed-loop run reports after each step.
#[derive(Debug, Clone, Copy)]
pub struct StepView<'a> {
    /// Index of the step just taken (0 = the first transition).
    pub step: usize,
    /// The action applied (after any fallback to holding).
    pub action: JointAction,
    /// The target-centric state after the step.
    pub state: &'a State,
    /// Plain cost `g` of that state, m^2.
    pub cost: f64,
    /// The target in the world frame after the step, when the run tracks it.
    pub target: Option<TargetState>,
}

/// The stream run `i` of an experiment draws its transitions (and its
/// initial condition, if random) from. `experiment` 0 is the steady state
/// (the stream `simulate_runs` has always used); other experiments get
/// their own family so they never share draws with it.
pub fn run_stream(seed: u64, experiment: u64, run: u64) -> Stream {
    if experiment == 0 {
        Stream::new(seed, Purpose::Evaluation, &[0, run])
    } else {
        Stream::new(seed, Purpose::Evaluation, &[3, experiment, run])
    }
}

/// One closed-loop run of `steps` steps from `start`, drawing from `rng`;
/// `observe` sees every step. `run` is passed to the strategy (its own
/// draws). With `target0` the world-frame target is tracked from there
/// (the draws replayed by [`TransitionKernel::target_motion`], so the
/// trajectory and costs are the same bits as without tracking).
#[allow(clippy::too_many_arguments)]
pub fn run_closed_loop(
    kernel: &TransitionKernel,
    strategy: &dyn Strategy,
    rng: &mut Stream,
    run: u64,
    start: State,
    steps: usize,
    target0: Option<TargetState>,
    observe: &mut dyn FnMut(&StepView<'_>),
) {
    let mut s = start;
    let mut target = target0;
    for t in 0..steps {
        let mut a = strategy.decide(&s, run, t);
        // An action outside U(r) is a strategy bug: hold instead.
        if !kernel.uav.rolls.is_allowed(s.uav[0].roll, a.0[0])
            || !kernel.uav.rolls.is_allowed(s.uav[1].roll, a.0[1])
        {
            a = JointAction([s.uav[0].roll, s.uav[1].roll]);
        }
        if let Some(tw) = &target {
            let d = kernel.target_motion(&s, a, rng);
            target = Some(TransitionKernel::move_target(tw, &d));
        }
        let (next, c) = kernel
            .step_one(&s, a, rng, CostKind::Plain)
            .unwrap_or((s, f64::NAN));
        s = next;
        observe(&StepView {
            step: t,
            action: a,
            state: &s,
            cost: c,
            target,
        });
    }
}

/// Runs `runs` closed-loop simulations of `steps` steps each, in parallel.
/// `initial(i, rng)` gives run i's start (drawn from the run's stream).
pub fn simulate_runs(
    kernel: &TransitionKernel,
    strategy: &dyn Strategy,
    seed: u64,
    runs: usize,
    steps: usize,
    warmup: usize,
    initial: &(dyn Fn(u64, &mut Stream) -> State + Sync),
) -> Vec<RunResult> {
    (0..runs as u64)
        .into_par_iter()
        .map(|i| {
            let mut rng = run_stream(seed, 0, i);
            let s = initial(i, &mut rng);
            let mut costs = Vec::with_capacity(steps);
            run_closed_loop(kernel, strategy, &mut rng, i, s, steps, None, &mut |v| {
                costs.push(v.cost)
            });
            let tail = &costs[warmup.min(steps)..];
            let mean_cost = tail.iter().sum::<f64>() / tail.len().max(1) as f64;
            RunResult { mean_cost, costs }
        })
        .collect()
}

/// Mean and standard error of the per-run means.
pub fn mean_and_se(results: &[RunResult]) -> (f64, f64) {
    let n = results.len() as f64;
    let mean = results.iter().map(|r| r.mean_cost).sum::<f64>() / n;
    let var = results.iter().map(|r| (r.mean_cost - mean).powi(2)).sum::<f64>() / (n - 1.0).max(1.0);
    (mean, (var / n).sqrt())
}
