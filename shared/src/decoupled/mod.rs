//! SPEC 6.1 decoupled-value features: the single-UAV action values
//! `Q_unc_j,k(z_j, u_j)` of a trained uncoordinated job, tabulated on its
//! grid for every step of a coordinated job, and their lookup.
//!
//! The coordinated fit of joint action `u = (u1, u2)` regresses the pathwise
//! cost on the quadratic basis plus these two columns (unpenalised): with
//! coefficients (1, 1) and a zero quadratic part its argmin is the
//! decoupled policy, so the quadratic terms only have to fit what
//! coordination adds.
//!
//! Steps are matched by *steps to go*: coordinated step `k` of horizon `K`
//! uses the uncoordinated step `k + (K_u - K)`, so a baseline trained over
//! a longer horizon (the best decoupled policy is often K_u > K) supplies
//! values with the same remaining horizon as the fit's response. A
//! policy-iteration job (SPEC 7.2, `[iteration]`) reads the first step
//! alone: `pi_0`'s values, both as features and as the base policy it
//! follows ([`DecoupledValues::decide`]).

use crate::model::config::{Config, RegressionConfig};
use crate::model::roll::RollIndex;
use crate::model::state::{JointAction, State, UavRel};
use crate::store::codec::{self, CodecError, Schema};
use crate::uncoordinated::{action_values, GridSpec, UncoordinatedContext, UncoordinatedError, ValueTable};
use serde::{Deserialize, Serialize};

pub use crate::regress::lasso::N_FEATURES;

/// Extra (unpenalised) regressors per fit of a job with this regression
/// config: [`N_FEATURES`] with decoupled-value features (one per UAV),
/// else 0. Here, not in the config, because this layer owns the features.
pub fn n_features(r: &RegressionConfig) -> usize {
    if r.decoupled_values.is_some() {
        N_FEATURES
    } else {
        0
    }
}

/// The uncoordinated step of coordinated step 0 when steps are matched by
/// steps to go (`K_u - K`); refused when the baseline plans over fewer.
fn steps_to_go_offset(ku: usize, horizon: usize) -> Result<usize, DecoupledError> {
    ku.checked_sub(horizon).ok_or_else(|| {
        DecoupledError::Invalid(format!(
            "the uncoordinated job plans over {ku} steps, fewer than the coordinated job's {horizon}: \
             train the baseline with uncoordinated.horizon >= {horizon}"
        ))
    })
}

const MAGIC: &[u8; 8] = b"TANDEMA\x01";
const SCHEMA: Schema = Schema {
    number: 1,
    checksummed: true,
};

/// Why feature tables cannot be built, read or used.
#[derive(Debug, thiserror::Error)]
pub enum DecoupledError {
    #[error("decoupled-value tables: {0}")]
    Invalid(String),
    #[error("decoupled-value tables are truncated or corrupt: {0}")]
    Decode(String),
    #[error(transparent)]
    Uncoordinated(#[from] UncoordinatedError),
}

impl From<CodecError> for DecoupledError {
    fn from(e: CodecError) -> Self {
        DecoupledError::Decode(match e {
            CodecError::Magic => "not a decoupled-value table file (bad magic header)".into(),
            CodecError::Schema { found } => format!("schema {found} is not supported"),
            CodecError::Checksum => "its SHA-256 checksum does not match its content".into(),
            CodecError::Decode(m) => m,
        })
    }
}

/// `Q_unc` of both altitudes for a run of coordinated steps.
#[derive(Clone, Serialize, Deserialize)]
pub struct DecoupledValues {
    /// Digest of the uncoordinated policy the tables were computed from.
    pub source_digest: String,
    pub grid: GridSpec,
    /// The coordinated step of `tables[0]` (a deployed policy keeps step 0 only).
    pub first_k: usize,
    /// Uncoordinated step = coordinated step + `offset` (equal steps to go).
    pub offset: usize,
    /// `tables[i][altitude]`: `Q_unc` of step `first_k + i`, three slots per
    /// grid state (`u - r + 1`), NaN where `u` is not allowed from `r`.
    pub tables: Vec<[Vec<f32>; 2]>,
}

/// Equal bits (NaN marks the unallowed slots, so `==` on floats would
/// make no table equal to itself).
impl PartialEq for DecoupledValues {
    fn eq(&self, o: &Self) -> bool {
        let bits = |t: &Vec<[Vec<f32>; 2]>| -> Vec<u32> {
            t.iter().flatten().flatten().map(|x| x.to_bits()).collect()
        };
        self.source_digest == o.source_digest
            && self.grid == o.grid
            && self.first_k == o.first_k
            && self.offset == o.offset
            && self.tables.len() == o.tables.len()
            && bits(&self.tables) == bits(&o.tables)
    }
}

/// Tens of MB of floats: the shape, not the values.
impl std::fmt::Debug for DecoupledValues {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("DecoupledValues")
            .field("source_digest", &self.source_digest)
            .field("first_k", &self.first_k)
            .field("offset", &self.offset)
            .field("steps", &self.tables.len())
            .field("grid_states", &self.grid.n_states())
            .finish()
    }
}

impl DecoupledValues {
    /// Tables for coordinated steps `0..horizon` from an uncoordinated job:
    /// `v_next(t, altitude)` reads its `V_t` (`t = K_u` the terminal table),
    /// asked for one step at a time so only two tables are held at once.
    /// Needs `K_u >= horizon`.
    pub fn build(
        ctx: &UncoordinatedContext,
        source_digest: &str,
        horizon: usize,
        v_next: impl FnMut(usize, usize) -> Result<ValueTable, DecoupledError>,
    ) -> Result<Self, DecoupledError> {
        let offset = steps_to_go_offset(ctx.horizon, horizon)?;
        Self::build_span(ctx, source_digest, offset, horizon, v_next)
    }

    /// The tables a job with config `cfg` reads of an uncoordinated job:
    /// a backward pass's `K` steps matched by steps to go, or, for policy
    /// iteration, the first step alone (`pi_0`, the decoupled policy).
    pub fn build_for(
        cfg: &Config,
        ctx: &UncoordinatedContext,
        source_digest: &str,
        v_next: impl FnMut(usize, usize) -> Result<ValueTable, DecoupledError>,
    ) -> Result<Self, DecoupledError> {
        let steps = Self::steps_for(cfg);
        if cfg.iteration.is_some() {
            Self::build_span(ctx, source_digest, 0, steps, v_next)
        } else {
            Self::build(ctx, source_digest, steps, v_next)
        }
    }

    /// How many steps of tables [`Self::build_for`] makes for `cfg`: one
    /// (`pi_0`) for policy iteration, else the job's `K`.
    pub fn steps_for(cfg: &Config) -> usize {
        if cfg.iteration.is_some() {
            1
        } else {
            cfg.timing.horizon
        }
    }

    /// Tables for coordinated steps `0..steps`, step `k` from uncoordinated
    /// step `k + offset` (`offset + steps <= K_u`).
    pub fn build_span(
        ctx: &UncoordinatedContext,
        source_digest: &str,
        offset: usize,
        steps: usize,
        mut v_next: impl FnMut(usize, usize) -> Result<ValueTable, DecoupledError>,
    ) -> Result<Self, DecoupledError> {
        if offset + steps > ctx.horizon {
            return Err(DecoupledError::Invalid(format!(
                "steps {offset}..{} of an uncoordinated job that plans over {}",
                offset + steps,
                ctx.horizon
            )));
        }
        let mut tables = Vec::with_capacity(steps);
        for k in 0..steps {
            let t = k + offset;
            let mut pair = [Vec::new(), Vec::new()];
            for (a, q) in pair.iter_mut().enumerate() {
                *q = action_values(ctx, a, t, &v_next(t + 1, a)?)?;
            }
            tables.push(pair);
        }
        Ok(DecoupledValues {
            source_digest: source_digest.to_string(),
            grid: ctx.grid.clone(),
            first_k: 0,
            offset,
            tables,
        })
    }

    /// The tables of step 0 alone: what the receding-horizon controller
    /// (always `mu_0`) needs, so a deployed policy carries 1/K of them.
    pub fn first_step(&self) -> Self {
        DecoupledValues {
            tables: self.tables.iter().take(1).cloned().collect(),
            ..self.clone()
        }
    }

    /// The decoupled policy at state `s`: each UAV the action of least
    /// `Q_unc` at the first step's tables (ties to the lower roll), which
    /// is the uncoordinated job's own `pi_0` when the tables start at its
    /// step 0 (up to the tables' f32 rounding of near-ties). A UAV off the
    /// grid's roll set holds its roll.
    pub fn decide(&self, s: &State) -> JointAction {
        JointAction(std::array::from_fn(|j| {
            let u = &s.uav[j];
            let q = self.lookup(self.first_k, j, u, s.v);
            let mut best: Option<(usize, f64)> = None;
            for (slot, &x) in q.iter().enumerate() {
                // NaN marks a slot not allowed from this roll.
                if !x.is_nan() && best.is_none_or(|(_, b)| x < b) {
                    best = Some((slot, x));
                }
            }
            // Slot d is roll r + d - 1; d = 0 from roll 0 is NaN above.
            best.and_then(|(slot, _)| (u.roll as usize + slot).checked_sub(1))
                .map_or(u.roll, |r| r as RollIndex)
        }))
    }

    /// Whether coordinated step `k` has tables.
    pub fn covers(&self, k: usize) -> bool {
        k >= self.first_k && k - self.first_k < self.tables.len()
    }

    /// `Q_unc` of UAV state `u` (its own altitude index `altitude`) at
    /// coordinated step `k` for each of its three actions `r - 1, r, r + 1`
    /// (NaN where not allowed). Positions and speeds outside the grid take
    /// its nearest edge. `k` must be covered (checked when a policy or job
    /// is built).
    #[inline(always)]
    pub fn lookup(&self, k: usize, altitude: usize, u: &UavRel, v: f64) -> [f64; 3] {
        let t = &self.tables[k - self.first_k][altitude];
        match self.grid.nearest(u, v) {
            Some(i) => [t[3 * i] as f64, t[3 * i + 1] as f64, t[3 * i + 2] as f64],
            None => [f64::NAN; 3],
        }
    }

    /// Checks the tables against a policy: the grid is over its roll set,
    /// there are `steps` steps of tables, every table has one triple per
    /// state, allowed slots are finite and the others NaN.
    pub fn check_grid(&self, roll_set_deg: &[f64], steps: usize) -> Result<(), DecoupledError> {
        let bad = |m: String| Err(DecoupledError::Invalid(m));
        if self.grid.roll_deg != roll_set_deg {
            return bad(format!(
                "built over the roll set {:?}, the policy's is {roll_set_deg:?}",
                self.grid.roll_deg
            ));
        }
        if self.tables.len() != steps {
            return bad(format!("{} steps of tables, expected {steps}", self.tables.len()));
        }
        let g = &self.grid;
        if g.side == 0 || g.headings == 0 || g.speeds == 0 || g.rolls() == 0 {
            return bad("empty grid".into());
        }
        let n = g.n_states();
        for (i, pair) in self.tables.iter().enumerate() {
            for (a, t) in pair.iter().enumerate() {
                let k = self.first_k + i;
                if t.len() != 3 * n {
                    return bad(format!(
                        "step {k}, altitude index {a}: {} values for {n} grid states x 3 actions",
                        t.len()
                    ));
                }
                for (s, q) in t.chunks_exact(3).enumerate() {
                    let r = g.block_coords(s / g.plane()).2 as i64;
                    for (d, &x) in q.iter().enumerate() {
                        let u = r + d as i64 - 1;
                        let allowed = (0..g.rolls() as i64).contains(&u);
                        if allowed != x.is_finite() {
                            return bad(format!(
                                "step {k}, altitude index {a}, state {s}, action slot {d}: {}",
                                if allowed {
                                    "not finite"
                                } else {
                                    "a value for an action not allowed"
                                }
                            ));
                        }
                    }
                }
            }
        }
        Ok(())
    }

    pub fn to_bytes(&self) -> Result<Vec<u8>, DecoupledError> {
        Ok(codec::encode(MAGIC, SCHEMA, self)?)
    }

    /// Decodes (checksum, framing) without checking against a config.
    pub fn from_bytes(bytes: &[u8]) -> Result<Self, DecoupledError> {
        Ok(codec::decode(MAGIC, &[SCHEMA], bytes)?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::config::Config;
    use crate::model::roll::RollLibrary;
    use crate::uncoordinated::{assemble, run_chunk, MirrorMode};

    /// The uncoordinated tests' small grid (20,280 states), K_u = 3.
    fn small() -> (Config, UncoordinatedContext) {
        let c = crate::uncoordinated::tests::small_cfg();
        let lib = RollLibrary::synthesize(&c).unwrap();
        let ctx = UncoordinatedContext::with_mode(&c, &lib, MirrorMode::Reduce).unwrap();
        (c, ctx)
    }

    /// Every `V_t` of both altitudes, `t = 0..=K_u`, solved as a job does.
    fn values(ctx: &UncoordinatedContext) -> Vec<[ValueTable; 2]> {
        let mut v: Vec<[ValueTable; 2]> = vec![[0, 1].map(|a| ctx.terminal(a).unwrap())];
        for k in (0..ctx.horizon).rev() {
            let next = &v[0];
            let t = [0usize, 1].map(|a| {
                let chunks = ctx
                    .tasks(a, k)
                    .into_iter()
                    .map(|t| run_chunk(ctx, t, &next[a]).unwrap())
                    .collect();
                assemble(ctx, a, k, chunks).unwrap()
            });
            v.insert(0, t);
        }
        v
    }

    /// The tables are the solver's own action values: at every state the
    /// minimum over its allowed slots is `V_t` and the lowest minimal slot
    /// is `pi_t`'s, bit for bit (one arithmetic), unallowed slots are NaN,
    /// the mirror state's values are the mirrored slots', and coordinated
    /// steps take the uncoordinated step with the same steps to go.
    #[test]
    fn tables_are_the_solvers_action_values() {
        let (cfg, ctx) = small();
        let v = values(&ctx);
        let d = DecoupledValues::build(&ctx, "src", 2, |t, a| Ok(v[t][a].clone())).unwrap();
        assert_eq!((d.first_k, d.offset, d.tables.len()), (0, 1, 2));
        d.check_grid(&cfg.uav.roll_set_deg, 2).unwrap();
        let g = &ctx.grid;
        for (k, pair) in d.tables.iter().enumerate() {
            let t = k + d.offset;
            for (a, q) in pair.iter().enumerate() {
                for s in 0..g.n_states() {
                    let r = g.block_coords(s / g.plane()).2;
                    let slots = &q[3 * s..3 * s + 3];
                    let (mut best, mut arg) = (f32::INFINITY, usize::MAX);
                    for (dlt, &x) in slots.iter().enumerate() {
                        let u = r as i64 + dlt as i64 - 1;
                        assert_eq!(
                            x.is_finite(),
                            (0..g.rolls() as i64).contains(&u),
                            "state {s} slot {dlt}"
                        );
                        if x < best {
                            (best, arg) = (x, u as usize);
                        }
                    }
                    assert_eq!(best.to_bits(), v[t][a].values[s].to_bits(), "V_{t} state {s}");
                    // pi_t is a minimal slot (ties: the lowest, or the
                    // mirror of the partner's choice for a copied state).
                    let pi = v[t][a].actions[s] as usize;
                    assert_eq!(
                        slots[pi + 1 - r].to_bits(),
                        best.to_bits(),
                        "pi_{t} state {s} (argmin {arg})"
                    );
                    // A state on the mirror axis is its own mirror, solved
                    // once with its own draws: no symmetry to copy.
                    let m = g.mirror(s);
                    for dlt in (0..3).filter(|_| m != s) {
                        assert_eq!(
                            slots[dlt].to_bits(),
                            q[3 * m + 2 - dlt].to_bits(),
                            "mirror of {s}"
                        );
                    }
                }
            }
        }
    }

    /// Policy iteration's base: the first step of `build_for` an
    /// `[iteration]` config is the solver's step 0 (offset 0), and `decide`
    /// at every grid state (both UAVs there) picks a slot of least `Q_unc`,
    /// which is `pi_0`'s own wherever that minimum is unique.
    #[test]
    fn decide_is_pi_0_of_the_first_table() {
        let (mut cfg, ctx) = small();
        cfg.timing.horizon = 1;
        cfg.iteration = Some(crate::model::config::IterationConfig {
            horizon: 10,
            base: "u".into(),
        });
        let v = values(&ctx);
        let d = DecoupledValues::build_for(&cfg, &ctx, "src", |t, a| Ok(v[t][a].clone())).unwrap();
        assert_eq!((d.first_k, d.offset, d.tables.len()), (0, 0, 1));
        d.check_grid(&cfg.uav.roll_set_deg, 1).unwrap();
        let g = &ctx.grid;
        let (mut unique, mut agree) = (0, 0);
        for s in 0..g.n_states() {
            let p = g.point(s);
            let u = UavRel {
                x: g.position(p.ix),
                y: g.position(p.iy),
                psi: g.heading(p.ih),
                roll: p.ir as RollIndex,
            };
            let a = d.decide(&State {
                uav: [u, u],
                v: g.speed(p.iv),
            });
            for (j, solved) in v[0].iter().enumerate() {
                let q = &d.tables[0][j][3 * s..3 * s + 3];
                let slot = a.0[j] as usize + 1 - p.ir;
                let min = q
                    .iter()
                    .copied()
                    .filter(|x| !x.is_nan())
                    .fold(f32::INFINITY, f32::min);
                assert_eq!(q[slot].to_bits(), min.to_bits(), "state {s}, UAV {j}");
                if q.iter().filter(|x| **x == min).count() == 1 {
                    unique += 1;
                    agree += usize::from(a.0[j] == solved.actions[s]);
                }
            }
        }
        assert!(unique > 0);
        assert_eq!(agree, unique, "decide differs from pi_0 at a unique minimum");
        // A span past the baseline's horizon is refused.
        assert!(
            DecoupledValues::build_span(&ctx, "src", ctx.horizon, 1, |t, a| Ok(v[t][a].clone())).is_err()
        );
    }

    /// Round trip; a flipped bit, a short horizon, the wrong roll set or a
    /// table of the wrong size are refused by name.
    #[test]
    fn codec_and_checks() {
        let (cfg, ctx) = small();
        let v = values(&ctx);
        let d = DecoupledValues::build(&ctx, "src", 3, |t, a| Ok(v[t][a].clone())).unwrap();
        let b = d.to_bytes().unwrap();
        assert_eq!(DecoupledValues::from_bytes(&b).unwrap(), d);
        assert_eq!(DecoupledValues::from_bytes(&b).unwrap().to_bytes().unwrap(), b);
        let mut flipped = b.clone();
        flipped[b.len() / 2] ^= 4;
        assert!(matches!(
            DecoupledValues::from_bytes(&flipped),
            Err(DecoupledError::Decode(_))
        ));
        let e = DecoupledValues::build(&ctx, "src", 4, |t, a| Ok(v[t][a].clone())).unwrap_err();
        assert!(
            e.to_string().contains("fewer than the coordinated job's 4"),
            "{e}"
        );
        assert!(d.check_grid(&[-20.0, 0.0, 20.0], 3).is_err());
        assert!(d.check_grid(&cfg.uav.roll_set_deg, 2).is_err());
        let mut short = d.clone();
        short.tables[1][0].pop();
        assert!(short
            .check_grid(&cfg.uav.roll_set_deg, 3)
            .unwrap_err()
            .to_string()
            .contains("step 1"));
        let first = d.first_step();
        assert!(first.covers(0) && !first.covers(1));
    }
}
