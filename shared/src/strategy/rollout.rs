//! The rollout strategy of SPEC 7.1: one step of policy improvement on top
//! of a base policy (decoupled or coordinated), computed online.
//!
//! Every period, for each allowed joint action `u`, simulate `N` futures of
//! `H` periods (`u` first, then the base policy) and score `u` by the mean
//! over futures of the summed fused cost. Futures are on common random
//! numbers: future `j` of every action replays the same stream, so the
//! contrasts the argmin compares carry far less noise than the levels. The
//! best action replaces the base policy's own action only when its estimated
//! gain exceeds `threshold` standard errors of the paired difference; with
//! exact scores rollout never does worse than its base.
//!
//! All futures of one decision advance together through the batched kernel
//! (one [`StateBatch`] of `actions x N` states), so a decision costs about
//! `9 N H` vectorised transitions and `9 N H` base decisions.

use crate::model::gec::CostKind;
use crate::model::kernel::{StateBatch, TransitionKernel};
use crate::model::state::{JointAction, State};
use crate::num::rng::{Purpose, Stream, StreamKey};
use crate::strategy::Strategy;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

/// Rollout parameters (SPEC 7.1).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RolloutParams {
    /// Futures per action, `N`.
    pub futures: usize,
    /// Periods per future, `H` (the action, then `H - 1` base decisions).
    pub horizon: usize,
    /// Standard errors the gain must exceed, `c`.
    pub threshold: f64,
    /// Seed of the futures' streams.
    pub seed: u64,
}

impl Default for RolloutParams {
    fn default() -> Self {
        RolloutParams {
            futures: 32,
            horizon: 10,
            threshold: 2.0,
            seed: 0,
        }
    }
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum RolloutError {
    #[error("rollout futures must be 2 (a standard error needs two) to {MAX_ROLLOUT_FUTURES}, got {0}")]
    Futures(usize),
    #[error("rollout horizon must be 1 to {max} periods, got {0}", max = crate::model::config::MAX_HORIZON)]
    Horizon(usize),
    #[error("rollout threshold must be finite and >= 0 standard errors, got {0}")]
    Threshold(f64),
}

/// Futures per action of one rollout decision: 300x the default 32, and
/// each decision simulates futures x actions x horizon periods.
pub const MAX_ROLLOUT_FUTURES: u64 = 10_000;

impl RolloutParams {
    pub fn validate(&self) -> Result<(), RolloutError> {
        if self.futures < 2 || self.futures as u64 > MAX_ROLLOUT_FUTURES {
            return Err(RolloutError::Futures(self.futures));
        }
        if self.horizon == 0 || self.horizon as u64 > crate::model::config::MAX_HORIZON {
            return Err(RolloutError::Horizon(self.horizon));
        }
        if !self.threshold.is_finite() || self.threshold < 0.0 {
            return Err(RolloutError::Threshold(self.threshold));
        }
        Ok(())
    }
}

/// What one decision saw: the scores behind the choice.
#[derive(Debug, Clone, PartialEq)]
pub struct RolloutDecision {
    /// The action applied.
    pub action: JointAction,
    /// The base policy's action.
    pub base: JointAction,
    /// Each allowed action and its mean summed cost over the futures, m^2.
    pub scores: Vec<(JointAction, f64)>,
    /// Estimated gain of the best action over the base action, m^2
    /// (mean paired difference), and its standard error.
    pub gain: f64,
    pub gain_se: f64,
}

impl RolloutDecision {
    /// The action of least finite score (rollout's choice at threshold 0);
    /// the base action if no score is finite.
    pub fn best_action(&self) -> JointAction {
        best_index(&self.scores).map_or(self.base, |i| self.scores[i].0)
    }
}

/// Futures per action scored in one round of an anytime decision: small
/// enough that a round is a small part of a budget (about 9 x 4 x H
/// transitions), large enough to fill the kernel's 4-lane groups.
pub const ROUND_FUTURES: usize = 4;

/// A decision and what it took: the futures scored per action (the
/// count it replays from) and the time used.
#[derive(Debug, Clone, PartialEq)]
pub struct AnytimeDecision {
    pub decision: RolloutDecision,
    pub futures: usize,
    pub elapsed: Duration,
}

/// The index of the least finite score.
fn best_index(scores: &[(JointAction, f64)]) -> Option<usize> {
    (0..scores.len())
        .filter(|&i| scores[i].1.is_finite())
        .min_by(|&a, &b| scores[a].1.total_cmp(&scores[b].1))
}

/// Rollout on top of `base`.
pub struct Rollout<'a> {
    kernel: &'a TransitionKernel,
    base: &'a dyn Strategy,
    params: RolloutParams,
    name: String,
    /// The slowest round of the last budgeted decision, ns: the first
    /// round of the next one is started only if it is predicted to end
    /// inside the budget (a budget shorter than a round flies the base
    /// action instead of overrunning).
    last_round_ns: AtomicU64,
}

impl<'a> Rollout<'a> {
    pub fn new(
        kernel: &'a TransitionKernel,
        base: &'a dyn Strategy,
        params: RolloutParams,
    ) -> Result<Self, RolloutError> {
        params.validate()?;
        Ok(Rollout {
            kernel,
            base,
            params,
            name: format!("rollout({})", base.name()),
            last_round_ns: AtomicU64::new(0),
        })
    }

    /// As [`new`](Self::new), with the anytime loop's round-time estimate
    /// (ns) carried over from an earlier `Rollout` on the same machine: a
    /// deployed controller builds one per decision.
    pub fn with_round_estimate(
        kernel: &'a TransitionKernel,
        base: &'a dyn Strategy,
        params: RolloutParams,
        round_ns: u64,
    ) -> Result<Self, RolloutError> {
        let r = Self::new(kernel, base, params)?;
        r.last_round_ns.store(round_ns, Ordering::Relaxed);
        Ok(r)
    }

    /// The round-time estimate (ns) the next budgeted decision starts from.
    pub fn round_estimate(&self) -> u64 {
        self.last_round_ns.load(Ordering::Relaxed)
    }

    pub fn params(&self) -> &RolloutParams {
        &self.params
    }

    /// The decision at `s` with all `N` futures; `(run, step)` key the
    /// futures' streams (and the base policy's own draws), so a decision is
    /// reproducible.
    pub fn decide_full(&self, s: &State, run: u64, step: usize) -> RolloutDecision {
        self.decide_anytime(s, run, step, None).decision
    }

    /// The decision at `s` from the first `futures` futures (at most `N`):
    /// the same bits as a budgeted decision that reached that many, so a
    /// logged decision replays from its count (and a budget's quality is
    /// evaluated deterministically at the counts it reached).
    pub fn decide_with_futures(&self, s: &State, run: u64, step: usize, futures: usize) -> AnytimeDecision {
        self.score_rounds(s, run, step, futures.min(self.params.futures), None)
    }

    /// The anytime decision: futures scored in rounds of
    /// [`ROUND_FUTURES`] per allowed action (on common random numbers, in
    /// stream order) until all `N` are scored or, with a `budget`, until
    /// another round would not end inside it (predicted from the slowest
    /// round so far, the first from the last budgeted decision's). The
    /// choice uses the futures scored with the same
    /// threshold rule; with fewer than two (the threshold needs a standard
    /// error) it is the base action.
    pub fn decide_anytime(
        &self,
        s: &State,
        run: u64,
        step: usize,
        budget: Option<Duration>,
    ) -> AnytimeDecision {
        self.score_rounds(s, run, step, self.params.futures, budget)
    }

    fn score_rounds(
        &self,
        s: &State,
        run: u64,
        step: usize,
        max_futures: usize,
        budget: Option<Duration>,
    ) -> AnytimeDecision {
        let started = Instant::now();
        let rolls = &self.kernel.uav.rolls;
        let base_action = self.base.decide(s, run, step);
        let actions = JointAction::allowed(rolls, s.roll_pair());
        let (na, h) = (actions.len(), self.params.horizon);
        let key = StreamKey::new(self.params.seed, Purpose::Evaluation, &[4, run, step as u64]);
        // totals[ai][j]: future j's summed cost under action ai. Future j of
        // every action replays stream j (common random numbers), whichever
        // round scores it, so the scores depend on the count alone.
        let mut totals: Vec<Vec<f64>> = vec![Vec::with_capacity(max_futures); na];
        let mut slowest = match budget {
            Some(_) => Duration::from_nanos(self.last_round_ns.load(Ordering::Relaxed)),
            None => Duration::ZERO,
        };
        let mut slowest_here = Duration::ZERO;
        let mut scored = 0;
        while scored < max_futures {
            if let Some(b) = budget {
                if started.elapsed() + slowest >= b {
                    break;
                }
            }
            let round_start = Instant::now();
            let nf = ROUND_FUTURES.min(max_futures - scored);
            let proto: Vec<Stream> = (scored..scored + nf).map(|j| key.stream(j as u64)).collect();
            let n = na * nf;
            let mut streams: Vec<Stream> = Vec::with_capacity(n);
            let mut batch = StateBatch::with_capacity(n);
            let mut act = Vec::with_capacity(n);
            for &a in &actions {
                for p in &proto {
                    batch.push(s);
                    streams.push(p.clone());
                    act.push(a);
                }
            }
            let mut total = vec![0.0; n];
            let mut cost = vec![0.0; n];
            for t in 0..h {
                if t > 0 {
                    for (i, a) in act.iter_mut().enumerate() {
                        // The base policy's decisions inside a future are keyed
                        // like its decisions at that future step of this run.
                        *a = self.base.decide(&batch.get(i), run, step + t);
                    }
                }
                // Actions come from U(r) (allowed set or a strategy that the
                // closed loop would also accept); a refusal ends the futures
                // early, which only makes every score the same partial sum.
                if self
                    .kernel
                    .step(
                        &mut batch.as_mut_slice(),
                        &act,
                        &mut streams,
                        CostKind::Plain,
                        &mut cost,
                    )
                    .is_err()
                {
                    break;
                }
                for (tot, c) in total.iter_mut().zip(&cost) {
                    *tot += c;
                }
            }
            for (ai, t) in totals.iter_mut().enumerate() {
                t.extend_from_slice(&total[ai * nf..(ai + 1) * nf]);
            }
            scored += nf;
            let took = round_start.elapsed();
            slowest_here = slowest_here.max(took);
            slowest = slowest.max(took);
        }
        if budget.is_some() {
            // This decision's own rounds: an estimate that follows the
            // machine (a loaded core) down as well as up. Without a round
            // (the estimate said none fits) it halves, so that one
            // preempted round cannot stop every later decision.
            let next = match scored {
                0 => self.last_round_ns.load(Ordering::Relaxed) / 2,
                _ => slowest_here.as_nanos() as u64,
            };
            self.last_round_ns.store(next, Ordering::Relaxed);
        }
        AnytimeDecision {
            decision: self.choose(base_action, &actions, &totals, scored),
            futures: scored,
            elapsed: started.elapsed(),
        }
    }

    /// The threshold rule on `nf` scored futures per action.
    fn choose(
        &self,
        base_action: JointAction,
        actions: &[JointAction],
        totals: &[Vec<f64>],
        nf: usize,
    ) -> RolloutDecision {
        if nf < 2 {
            return RolloutDecision {
                action: base_action,
                base: base_action,
                scores: Vec::new(),
                gain: 0.0,
                gain_se: 0.0,
            };
        }
        let score = |ai: usize| totals[ai].iter().sum::<f64>() / nf as f64;
        let scores: Vec<(JointAction, f64)> = (0..actions.len()).map(|ai| (actions[ai], score(ai))).collect();
        let best = best_index(&scores);
        let base_idx = actions.iter().position(|&a| a == base_action);
        let (action, gain, gain_se) = match (best, base_idx) {
            (Some(bi), Some(si)) if bi != si => {
                let d: Vec<f64> = (0..nf).map(|j| totals[si][j] - totals[bi][j]).collect();
                let mean = d.iter().sum::<f64>() / nf as f64;
                let var = d.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (nf - 1) as f64;
                let se = (var / nf as f64).sqrt();
                let a = if mean > self.params.threshold * se {
                    actions[bi]
                } else {
                    base_action
                };
                (a, mean, se)
            }
            // The base action is the best (or not allowed: then the best).
            (Some(bi), None) => (actions[bi], f64::NAN, f64::NAN),
            _ => (base_action, 0.0, 0.0),
        };
        RolloutDecision {
            action,
            base: base_action,
            scores,
            gain,
            gain_se,
        }
    }
}

impl Strategy for Rollout<'_> {
    fn name(&self) -> &str {
        &self.name
    }

    fn decide(&self, s: &State, run: u64, step: usize) -> JointAction {
        self.decide_full(s, run, step).action
    }
    /// The base's: rollout simulates from any state, but its futures
    /// follow the base, which clamps there.
    fn outside_domain(&self, s: &State) -> u8 {
        self.base.outside_domain(s)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::strategy::closed_loop::{initial_condition, simulate_runs, RandomStrategy};

    use crate::model::kernel::quick_test_kernel as setup;

    /// Holds both rolls: a weak but valid base policy.
    struct Hold;
    impl Strategy for Hold {
        fn name(&self) -> &str {
            "hold"
        }
        fn decide(&self, s: &State, _: u64, _: usize) -> JointAction {
            JointAction([s.uav[0].roll, s.uav[1].roll])
        }
    }

    #[test]
    fn bad_params_are_refused() {
        let (_, k) = setup();
        for p in [
            RolloutParams {
                futures: 1,
                ..Default::default()
            },
            RolloutParams {
                horizon: 0,
                ..Default::default()
            },
            RolloutParams {
                threshold: -1.0,
                ..Default::default()
            },
            RolloutParams {
                threshold: f64::NAN,
                ..Default::default()
            },
        ] {
            assert!(Rollout::new(&k, &Hold, p).is_err(), "{p:?}");
        }
    }

    #[test]
    fn decisions_are_reproducible_and_allowed() {
        let (cfg, k) = setup();
        let r = Rollout::new(
            &k,
            &Hold,
            RolloutParams {
                futures: 8,
                horizon: 3,
                ..Default::default()
            },
        )
        .unwrap();
        let mut rng = Stream::new(3, Purpose::Test, &[]);
        for i in 0..20 {
            let s = initial_condition(&cfg, &k.uav.rolls, &mut rng);
            let d1 = r.decide_full(&s, i, 5);
            let d2 = r.decide_full(&s, i, 5);
            assert_eq!(d1, d2);
            assert!(JointAction::allowed(&k.uav.rolls, s.roll_pair()).contains(&d1.action));
            assert_eq!(
                d1.scores.len(),
                JointAction::allowed(&k.uav.rolls, s.roll_pair()).len()
            );
            // Either the base action or one whose gain cleared the bar.
            assert!(d1.action == d1.base || d1.gain > 2.0 * d1.gain_se);
        }
    }

    /// The decision as it was made before rounds: every future of every
    /// action in one batch (the oracle the rounds must reproduce bit for bit).
    fn one_batch(r: &Rollout<'_>, s: &State, run: u64, step: usize) -> Vec<(JointAction, f64)> {
        let actions = JointAction::allowed(&r.kernel.uav.rolls, s.roll_pair());
        let (nf, h) = (r.params.futures, r.params.horizon);
        let key = StreamKey::new(r.params.seed, Purpose::Evaluation, &[4, run, step as u64]);
        let mut streams = Vec::new();
        let mut batch = StateBatch::with_capacity(actions.len() * nf);
        let mut act = Vec::new();
        for &a in &actions {
            for j in 0..nf as u64 {
                batch.push(s);
                streams.push(key.stream(j));
                act.push(a);
            }
        }
        let n = act.len();
        let (mut total, mut cost) = (vec![0.0; n], vec![0.0; n]);
        for t in 0..h {
            if t > 0 {
                for (i, a) in act.iter_mut().enumerate() {
                    *a = r.base.decide(&batch.get(i), run, step + t);
                }
            }
            r.kernel
                .step(
                    &mut batch.as_mut_slice(),
                    &act,
                    &mut streams,
                    CostKind::Plain,
                    &mut cost,
                )
                .unwrap();
            for (tot, c) in total.iter_mut().zip(&cost) {
                *tot += c;
            }
        }
        (0..actions.len())
            .map(|ai| {
                (
                    actions[ai],
                    total[ai * nf..(ai + 1) * nf].iter().sum::<f64>() / nf as f64,
                )
            })
            .collect()
    }

    /// Rounds of futures give the one-batch scores bit for bit, at every
    /// count (a count that is not a multiple of the round included), and a
    /// budgeted decision equals the decision from the count it reached.
    #[test]
    fn rounds_reproduce_one_batch_and_budgets_replay_from_their_count() {
        let (cfg, k) = setup();
        let base = crate::strategy::standoff::StandoffStrategy::new(&cfg);
        let mut rng = Stream::new(4, Purpose::Test, &[]);
        for (i, nf) in [2usize, 5, 8, 13].into_iter().enumerate() {
            let p = RolloutParams {
                futures: nf,
                horizon: 3,
                threshold: 0.5,
                seed: 2,
            };
            let r = Rollout::new(&k, &base, p).unwrap();
            for step in 0..5 {
                let s = initial_condition(&cfg, &k.uav.rolls, &mut rng);
                let d = r.decide_anytime(&s, i as u64, step, None);
                assert_eq!(d.futures, nf);
                let want = one_batch(&r, &s, i as u64, step);
                let bits =
                    |v: &[(JointAction, f64)]| v.iter().map(|(a, x)| (*a, x.to_bits())).collect::<Vec<_>>();
                assert_eq!(bits(&d.decision.scores), bits(&want), "N {nf}");
                // A budget that stops after some rounds: the same bits as
                // the decision replayed from its count.
                let b = r.decide_anytime(&s, i as u64, step, Some(Duration::from_micros(150)));
                let replay = r.decide_with_futures(&s, i as u64, step, b.futures);
                assert_eq!((b.decision, b.futures), (replay.decision, replay.futures));
            }
        }
    }

    /// No time, no futures: the base action (the threshold needs two).
    #[test]
    fn a_budget_too_small_for_two_futures_flies_the_base_action() {
        let (cfg, k) = setup();
        let r = Rollout::new(&k, &Hold, RolloutParams::default()).unwrap();
        let mut rng = Stream::new(5, Purpose::Test, &[]);
        for _ in 0..10 {
            let s = initial_condition(&cfg, &k.uav.rolls, &mut rng);
            let d = r.decide_anytime(&s, 0, 0, Some(Duration::ZERO));
            assert_eq!(d.futures, 0);
            assert_eq!(d.decision.action, Hold.decide(&s, 0, 0));
            let one = r.decide_with_futures(&s, 0, 0, 1);
            assert_eq!((one.futures, one.decision.action), (1, Hold.decide(&s, 0, 0)));
        }
    }

    #[test]
    fn an_infinite_threshold_flies_the_base_policy() {
        // c = huge: every decision falls back to the base action, so the
        // closed loop is bit-identical to the base policy's.
        let (cfg, k) = setup();
        let base = RandomStrategy {
            rolls: k.uav.rolls.clone(),
            seed: 9,
        };
        let r = Rollout::new(
            &k,
            &base,
            RolloutParams {
                futures: 4,
                horizon: 2,
                threshold: 1e300,
                seed: 1,
            },
        )
        .unwrap();
        let init = |_: u64, rng: &mut Stream| initial_condition(&cfg, &k.uav.rolls, rng);
        let a = simulate_runs(&k, &r, 7, 6, 20, 5, &init);
        let b = simulate_runs(&k, &base, 7, 6, 20, 5, &init);
        assert_eq!(a, b);
    }

    #[test]
    fn rollout_improves_on_its_base() {
        // Rollout of the standoff baseline against standoff itself on
        // common random numbers: 40 runs x 60 steps. The tolerance is the
        // paired difference's standard error over runs: rollout must be
        // better by more than 3 of them (standoff flies 145 m^2 on quick
        // against 76 for a one-step lookahead, so the true gap is large).
        let (cfg, k) = setup();
        let base = crate::strategy::standoff::StandoffStrategy::new(&cfg);
        let r = Rollout::new(
            &k,
            &base,
            RolloutParams {
                futures: 8,
                horizon: 4,
                threshold: 2.0,
                seed: 1,
            },
        )
        .unwrap();
        let init = |_: u64, rng: &mut Stream| initial_condition(&cfg, &k.uav.rolls, rng);
        let a = simulate_runs(&k, &r, 11, 40, 60, 10, &init);
        let b = simulate_runs(&k, &base, 11, 40, 60, 10, &init);
        let d: Vec<f64> = a.iter().zip(&b).map(|(x, y)| y.mean_cost - x.mean_cost).collect();
        let n = d.len() as f64;
        let m = d.iter().sum::<f64>() / n;
        let se = (d.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (n - 1.0) / n).sqrt();
        assert!(m > 3.0 * se, "gain {m} se {se}");
    }
}
