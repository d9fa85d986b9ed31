//! What an evaluation runs: SPEC 8's numbers from the config, validated.

use super::protocol::*;
use crate::model::config::Config;
use crate::model::roll::RollSet;
use crate::model::state::{State, UavRel};
use serde::{Deserialize, Serialize};

/// What to run. [`EvalPlan::from_config`] gives SPEC 8 with the config's
/// numbers; callers override fields (runs, seed, ...) and [`evaluate`]
/// validates.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EvalPlan {
    pub seed: u64,
    /// Steady-state runs `N`.
    pub runs: usize,
    /// Steps per steady-state run.
    pub steps: usize,
    /// Steps dropped before averaging.
    pub warmup: usize,
    pub transient_runs: usize,
    /// Steps of each transient run (the warm-up: what the steady state drops).
    pub transient_steps: usize,
    /// Transient start `(x1, y1, psir1_deg, r1_deg, x2, y2, psir2_deg, r2_deg, v)`.
    pub transient_z0: [f64; 9],
    /// m^2.
    pub cost_threshold: f64,
    /// Control period, s.
    pub ts: f64,
    /// Steady-state run recorded in the world frame for the sample figures.
    pub sample_run: u64,
    /// Steps of that record.
    pub sample_steps: usize,
    /// Upper edge of both axes of the joint range histogram, m.
    pub range_max: f64,
    /// Keep every steady step's record and every transient cost (for dumps
    /// and tests; `runs x steps` memory).
    pub keep_steps: bool,
}

impl EvalPlan {
    pub fn from_config(cfg: &Config) -> Self {
        let e = &cfg.evaluation;
        let widest = (cfg.mesh.rho_mean + cfg.mesh.truncation * cfg.mesh.rho_std)
            .max(crate::strategy::standoff::max_commanded_radius(cfg));
        EvalPlan {
            seed: cfg.seed,
            runs: e.runs,
            steps: e.steps,
            warmup: e.warmup,
            transient_runs: e.transient_runs,
            transient_steps: e.warmup.max(1),
            transient_z0: e.transient_z0,
            cost_threshold: e.cost_threshold,
            ts: cfg.timing.ts,
            sample_run: 0,
            sample_steps: ((SAMPLE_SECONDS / cfg.timing.ts).ceil() as usize).min(e.steps),
            // Whole 50 m, with room beyond the widest orbit or mesh radius.
            range_max: 50.0 * (1.5 * widest / 50.0).ceil(),
            keep_steps: false,
        }
    }

    pub fn validate(&self) -> Result<(), EvalError> {
        let bad = |field, rule: &str| {
            Err(EvalError::Invalid {
                field,
                rule: rule.to_string(),
            })
        };
        if self.runs == 0 {
            return bad("runs", "must be at least 1");
        }
        if self.warmup >= self.steps {
            return bad("warmup", "must be below steps");
        }
        if self.transient_runs == 0 {
            return bad("transient_runs", "must be at least 1");
        }
        if self.transient_steps == 0 {
            return bad("transient_steps", "must be at least 1");
        }
        if !(self.ts > 0.0 && self.ts.is_finite()) {
            return bad("ts", "must be a positive number of seconds");
        }
        if !self.cost_threshold.is_finite() {
            return bad("cost_threshold", "must be a finite number of m^2");
        }
        if !(self.range_max > 0.0 && self.range_max.is_finite()) {
            return bad("range_max", "must be a positive number of metres");
        }
        if self.sample_run >= self.runs as u64 {
            return bad("sample_run", "must be one of the steady-state runs");
        }
        if self.sample_steps > self.steps {
            return bad("sample_steps", "must not exceed steps");
        }
        Ok(())
    }

    /// Steps averaged per steady-state run.
    pub fn steady_steps(&self) -> usize {
        self.steps - self.warmup
    }

    /// The transient start as a state (rolls must be in `rolls`; a config
    /// that passed validation guarantees it).
    pub fn transient_start(&self, rolls: &RollSet) -> Result<State, EvalError> {
        let z = &self.transient_z0;
        let roll = |deg: f64| {
            rolls.index_of_deg(deg).ok_or(EvalError::Invalid {
                field: "transient_z0",
                rule: format!("roll {deg} deg is not in the roll set"),
            })
        };
        Ok(State {
            uav: [
                UavRel {
                    x: z[0],
                    y: z[1],
                    psi: crate::num::trig::wrap_angle(z[2].to_radians()),
                    roll: roll(z[3])?,
                },
                UavRel {
                    x: z[4],
                    y: z[5],
                    psi: crate::num::trig::wrap_angle(z[6].to_radians()),
                    roll: roll(z[7])?,
                },
            ],
            v: z[8],
        })
    }
}
