//! What the policy and rollout benches share: random coefficients (timing
//! does not depend on their values) and random states with random rolls.

use tandem::rmc::policy::StepQ;
use tandem::rmc::training::TrainingContext;
use tandem::strategy::closed_loop::initial_condition;
use tandem::{State, Stream};

/// `Q_k` with every coefficient uniform on [-1, 1].
pub fn random_q(k: usize, ctx: &TrainingContext, rng: &mut Stream) -> StepQ {
    let mut q = StepQ::zeros(k, ctx.roll_pairs().len(), ctx.n_cells());
    for c in q.coef.iter_mut() {
        *c = rng.uniform_in(-1.0, 1.0);
    }
    q
}

/// `n` steady-state initial conditions with both rolls drawn from the set.
pub fn random_states(ctx: &TrainingContext, n: usize, rng: &mut Stream) -> Vec<State> {
    let rolls = ctx.eval.rolls.len();
    (0..n)
        .map(|_| {
            let mut s = initial_condition(&ctx.config, &ctx.eval.rolls, rng);
            s.uav[0].roll = rng.below(rolls) as u8;
            s.uav[1].roll = rng.below(rolls) as u8;
            s
        })
        .collect()
}
