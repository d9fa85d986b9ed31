//! One run's records: time averages, per-step records, the sample run.

use super::protocol::*;
use crate::model::config::Config;
use crate::model::gec::CostKind;
use crate::model::kernel::TransitionKernel;
use crate::model::roll::RollSet;
use crate::model::state::State;
use crate::model::target::TargetState;
use crate::strategy::closed_loop::{initial_condition, run_closed_loop, run_stream};
use crate::strategy::{Strategy, DOMAIN_FIELDS};
use serde::{Deserialize, Serialize};

/// Time averages of one steady-state run (over the steps after warm-up).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunStats {
    pub run: u64,
    /// Mean plain cost `g`, m^2.
    pub mean_cost: f64,
    /// Mean separation angle, rad.
    pub mean_gamma: f64,
    /// Mean planar distances, m.
    pub mean_rho: [f64; 2],
    /// Steps with cost above the threshold.
    pub over_threshold: u32,
    /// Largest per-step cost, m^2.
    pub max_cost: f64,
}

/// One step's record: the state after the step.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct StepRecord {
    pub cost: f64,
    pub rho: [f64; 2],
    /// Separation angle, rad.
    pub gamma: f64,
}

impl StepRecord {
    pub(super) fn of(s: &State, cost: f64) -> Self {
        StepRecord {
            cost,
            rho: [s.uav[0].range(), s.uav[1].range()],
            gamma: s.separation(),
        }
    }
}

/// How often states left a strategy's domain
/// ([`Strategy::outside_domain`]): where a fitted policy clamps, its
/// decisions are extrapolations of the fit.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct DomainExits {
    /// States seen (an evaluation's: after the warm-up).
    pub states: u64,
    /// Those outside the domain in any coordinate.
    pub any: u64,
    /// Those outside it along each of [`DOMAIN_FIELDS`].
    pub by_field: [u64; DOMAIN_FIELDS.len()],
}

impl DomainExits {
    pub fn add(&mut self, bits: u8) {
        self.states += 1;
        self.any += u64::from(bits != 0);
        for (i, n) in self.by_field.iter_mut().enumerate() {
            *n += u64::from(bits >> i & 1);
        }
    }

    pub(super) fn merge(&mut self, o: &DomainExits) {
        self.states += o.states;
        self.any += o.any;
        for (a, b) in self.by_field.iter_mut().zip(&o.by_field) {
            *a += b;
        }
    }

    /// The share of states outside the domain.
    pub fn share(&self) -> f64 {
        self.any as f64 / self.states.max(1) as f64
    }

    /// Each coordinate's share, in [`DOMAIN_FIELDS`] order.
    pub fn field_shares(&self) -> Vec<(&'static str, f64)> {
        DOMAIN_FIELDS
            .iter()
            .zip(&self.by_field)
            .map(|(f, n)| (*f, *n as f64 / self.states.max(1) as f64))
            .collect()
    }
}

/// A run in the world frame: x east, y north (m), headings counter-
/// clockwise from east (rad). Index 0 is the start, index t the state
/// after step t.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SampleRun {
    pub strategy: String,
    pub run: u64,
    /// s.
    pub time: Vec<f64>,
    /// Target `(x, y, heading, speed)`.
    pub target: Vec<[f64; 4]>,
    /// Per UAV `(x, y, heading, roll state in deg)`.
    pub uav: [Vec<[f64; 4]>; 2],
    pub rho: Vec<[f64; 2]>,
    /// rad.
    pub gamma: Vec<f64>,
    /// m^2.
    pub cost: Vec<f64>,
    /// Its states after each step outside the strategy's domain (not in
    /// figure data: a count, not a record).
    #[serde(skip)]
    pub outside: DomainExits,
}

impl SampleRun {
    pub(super) fn new(strategy: &str, run: u64) -> Self {
        SampleRun {
            strategy: strategy.to_string(),
            run,
            time: Vec::new(),
            target: Vec::new(),
            uav: [Vec::new(), Vec::new()],
            rho: Vec::new(),
            gamma: Vec::new(),
            cost: Vec::new(),
            outside: DomainExits::default(),
        }
    }

    pub(super) fn push(&mut self, time: f64, t: &TargetState, s: &State, cost: f64, rolls: &RollSet) {
        self.time.push(time);
        self.target.push([t.x, t.y, t.psi, t.v]);
        for j in 0..2 {
            let p = s.uav[j].to_world(t);
            self.uav[j].push([p.x, p.y, p.psi, rolls.deg(p.roll)]);
        }
        let r = StepRecord::of(s, cost);
        self.rho.push(r.rho);
        self.gamma.push(r.gamma);
        self.cost.push(cost);
    }

    pub fn len(&self) -> usize {
        self.time.len()
    }

    pub fn is_empty(&self) -> bool {
        self.time.is_empty()
    }
}

/// The target's world start of every recorded run: at the origin heading
/// east (the target-centric state fixes everything else).
pub(super) fn target_start(s: &State) -> TargetState {
    TargetState {
        x: 0.0,
        y: 0.0,
        psi: 0.0,
        v: s.v,
    }
}

/// The steady-state initial condition of run `run` and its stream, ready
/// for the first transition (what `simulate_runs` does).
pub(super) fn steady_start(
    cfg: &Config,
    rolls: &RollSet,
    seed: u64,
    run: u64,
) -> (State, crate::num::rng::Stream) {
    let mut rng = run_stream(seed, STEADY, run);
    let s = initial_condition(cfg, rolls, &mut rng);
    (s, rng)
}

/// One steady-state run of `steps` steps recorded in the world frame
/// (`tandem simulate`; also the sample run of [`evaluate`], same bits).
pub fn sample_run(
    cfg: &Config,
    kernel: &TransitionKernel,
    strategy: &dyn Strategy,
    seed: u64,
    run: u64,
    steps: usize,
) -> SampleRun {
    let rolls = &kernel.uav.rolls;
    let (s0, mut rng) = steady_start(cfg, rolls, seed, run);
    let mut rec = SampleRun::new(strategy.name(), run);
    let t0 = target_start(&s0);
    rec.push(0.0, &t0, &s0, kernel.cost(CostKind::Plain, &s0), rolls);
    let ts = cfg.timing.ts;
    run_closed_loop(kernel, strategy, &mut rng, run, s0, steps, Some(t0), &mut |v| {
        if let Some(t) = &v.target {
            rec.push((v.step + 1) as f64 * ts, t, v.state, v.cost, rolls);
        }
        rec.outside.add(strategy.outside_domain(v.state));
    });
    rec
}
