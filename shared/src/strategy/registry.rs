//! The one registry of strategies: every strategy a user can name (in
//! `tandem eval`, `tandem simulate` and the Python package) is one entry of
//! [`REGISTRY`], so a new strategy is its own file plus one line here.
//!
//! An entry builds its strategy from [`Inputs`]: the models of the run and
//! the policies the caller has loaded (a fitted policy, an uncoordinated
//! baseline). Loading them is the caller's (a store, a file); checking that
//! a strategy has what it needs, and saying what is missing, is here.

use crate::model::config::Config;
use crate::model::kernel::TransitionKernel;
use crate::strategy::closed_loop::GreedyStrategy;
use crate::strategy::rollout::{Rollout, RolloutError, RolloutParams};
use crate::strategy::standoff::StandoffStrategy;
use crate::strategy::Strategy;

/// What strategies are built from. `coordinated` and `uncoordinated` are
/// the caller's loaded policies, flown as strategies (a
/// [`crate::rmc::policy::Controller`], an
/// [`crate::strategy::uncoordinated::UncoordinatedStrategy`]).
#[derive(Clone, Copy)]
pub struct Inputs<'a> {
    pub config: &'a Config,
    pub kernel: &'a TransitionKernel,
    /// The run's seed: a strategy's own draws (greedy, rollout) are keyed by it.
    pub seed: u64,
    pub coordinated: Option<&'a dyn Strategy>,
    pub uncoordinated: Option<&'a dyn Strategy>,
    /// Rollout's parameters and the name of its base (an entry whose
    /// strategy is one of the inputs: `coordinated` or `uncoordinated`).
    pub rollout: Option<(RolloutParams, &'a str)>,
}

/// Why a strategy cannot be built from the inputs given.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum RegistryError {
    #[error("strategy `{name}`: unknown; expected one of {}", names().join(", "))]
    Unknown { name: String },
    /// `needs` says what the caller must supply, in its own words.
    #[error("strategy `{name}` needs {needs}")]
    Missing { name: &'static str, needs: Need },
    #[error("rollout base `{0}`: expected coordinated or uncoordinated")]
    RolloutBase(String),
    #[error(transparent)]
    Rollout(#[from] RolloutError),
}

/// An input a strategy needs that was not given (callers map it to their
/// flag or argument).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Need {
    /// A fitted coordinated policy.
    Policy,
    /// An uncoordinated baseline job.
    Uncoordinated,
    /// Rollout parameters.
    RolloutParams,
}

impl std::fmt::Display for Need {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Need::Policy => "a fitted policy",
            Need::Uncoordinated => "an uncoordinated baseline job",
            Need::RolloutParams => "rollout parameters",
        })
    }
}

type Build = for<'a> fn(&Inputs<'a>) -> Result<Box<dyn Strategy + 'a>, RegistryError>;

/// One strategy a user can name.
pub struct Entry {
    pub name: &'static str,
    /// One line for `--help`.
    pub help: &'static str,
    build: Build,
}

/// Every named strategy, in the order `--help` lists them.
pub const REGISTRY: &[Entry] = &[
    Entry {
        name: "coordinated",
        help: "the job's fitted policy (mu_0, receding horizon)",
        build: |i| Ok(Box::new(Input(need(i.coordinated, "coordinated", Need::Policy)?))),
    },
    Entry {
        name: "standoff",
        help: "coordinated standoff tracking (Lyapunov guidance field, phase control)",
        build: |i| Ok(Box::new(StandoffStrategy::new(i.config))),
    },
    Entry {
        name: "greedy",
        help: "one-step lookahead on the fused cost",
        build: |i| {
            Ok(Box::new(GreedyStrategy {
                kernel: i.kernel,
                samples: i.config.evaluation.greedy_samples,
                seed: i.seed,
            }))
        },
    },
    Entry {
        name: "uncoordinated",
        help: "each UAV's own single-UAV policy (an uncoordinated baseline job)",
        build: |i| {
            Ok(Box::new(Input(need(
                i.uncoordinated,
                "uncoordinated",
                Need::Uncoordinated,
            )?)))
        },
    },
    Entry {
        name: "rollout",
        help: "rollout (SPEC 7.1) on top of a base policy",
        build: build_rollout,
    },
];

/// The names users can type, in registry order.
pub fn names() -> Vec<&'static str> {
    REGISTRY.iter().map(|e| e.name).collect()
}

/// The entry named `name`.
pub fn lookup(name: &str) -> Result<&'static Entry, RegistryError> {
    REGISTRY
        .iter()
        .find(|e| e.name == name)
        .ok_or_else(|| RegistryError::Unknown {
            name: name.to_string(),
        })
}

/// The strategy named `name`, built from `inputs`.
pub fn build<'a>(name: &str, inputs: &Inputs<'a>) -> Result<Box<dyn Strategy + 'a>, RegistryError> {
    (lookup(name)?.build)(inputs)
}

fn need<'a>(
    s: Option<&'a dyn Strategy>,
    name: &'static str,
    needs: Need,
) -> Result<&'a dyn Strategy, RegistryError> {
    s.ok_or(RegistryError::Missing { name, needs })
}

/// Rollout's base is one of the loaded policies, borrowed for as long as
/// the inputs live (a rollout never owns its base).
fn build_rollout<'a>(i: &Inputs<'a>) -> Result<Box<dyn Strategy + 'a>, RegistryError> {
    let Some((params, base)) = i.rollout else {
        return Err(RegistryError::Missing {
            name: "rollout",
            needs: Need::RolloutParams,
        });
    };
    let b = match base {
        "coordinated" => need(i.coordinated, "rollout", Need::Policy)?,
        "uncoordinated" => need(i.uncoordinated, "rollout", Need::Uncoordinated)?,
        other => return Err(RegistryError::RolloutBase(other.to_string())),
    };
    Ok(Box::new(Rollout::new(i.kernel, b, params)?))
}

/// A loaded policy passed through as the strategy it already is.
struct Input<'a>(&'a dyn Strategy);

impl Strategy for Input<'_> {
    fn name(&self) -> &str {
        self.0.name()
    }
    fn decide(
        &self,
        s: &crate::model::state::State,
        run: u64,
        step: usize,
    ) -> crate::model::state::JointAction {
        self.0.decide(s, run, step)
    }
    fn outside_domain(&self, s: &crate::model::state::State) -> u8 {
        self.0.outside_domain(s)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::roll::RollLibrary;

    fn setup() -> (Config, TransitionKernel) {
        let cfg = Config::preset("quick").unwrap();
        let lib = RollLibrary::synthesize(&cfg).unwrap();
        let kernel = TransitionKernel::new(&cfg, &lib);
        (cfg, kernel)
    }

    #[test]
    fn every_entry_builds_or_names_what_it_needs() {
        let (cfg, kernel) = setup();
        let bare = Inputs {
            config: &cfg,
            kernel: &kernel,
            seed: 1,
            coordinated: None,
            uncoordinated: None,
            rollout: None,
        };
        let n = names();
        for known in ["coordinated", "standoff", "greedy", "uncoordinated", "rollout"] {
            assert!(n.contains(&known), "{n:?}");
        }
        let unique: std::collections::BTreeSet<_> = n.iter().collect();
        assert_eq!(unique.len(), n.len(), "a name registered twice: {n:?}");
        // Standoff and greedy need the models alone; their names are the
        // registry's (eval's summary keys them by name).
        for n in ["standoff", "greedy"] {
            assert_eq!(build(n, &bare).unwrap().name(), n);
        }
        let missing = |n: &str| build(n, &bare).err().unwrap();
        assert_eq!(
            missing("coordinated"),
            RegistryError::Missing {
                name: "coordinated",
                needs: Need::Policy
            }
        );
        assert_eq!(
            missing("uncoordinated"),
            RegistryError::Missing {
                name: "uncoordinated",
                needs: Need::Uncoordinated
            }
        );
        assert_eq!(
            missing("rollout"),
            RegistryError::Missing {
                name: "rollout",
                needs: Need::RolloutParams
            }
        );
        let e = missing("nope").to_string();
        assert!(
            e.contains("`nope`") && e.contains("coordinated, standoff, greedy"),
            "{e}"
        );
    }

    #[test]
    fn rollout_flies_its_base_from_the_inputs() {
        let (cfg, kernel) = setup();
        let standoff = StandoffStrategy::new(&cfg);
        let params = RolloutParams {
            futures: 2,
            horizon: 2,
            threshold: 0.0,
            seed: 3,
        };
        let with = |base| Inputs {
            config: &cfg,
            kernel: &kernel,
            seed: 3,
            coordinated: Some(&standoff),
            uncoordinated: None,
            rollout: Some((params, base)),
        };
        assert_eq!(
            build("rollout", &with("coordinated")).unwrap().name(),
            "rollout(standoff)"
        );
        assert_eq!(
            build("rollout", &with("uncoordinated")).err(),
            Some(RegistryError::Missing {
                name: "rollout",
                needs: Need::Uncoordinated
            })
        );
        assert_eq!(
            build("rollout", &with("greedy")).err(),
            Some(RegistryError::RolloutBase("greedy".into()))
        );
        // A pass-through keeps the input's own name and decisions.
        let c = build("coordinated", &with("coordinated")).unwrap();
        assert_eq!(c.name(), standoff.name());
        let rolls = crate::model::roll::RollSet::from_config(&cfg);
        let s = crate::strategy::closed_loop::initial_condition(
            &cfg,
            &rolls,
            &mut crate::strategy::closed_loop::run_stream(1, 0, 0),
        );
        assert_eq!(c.decide(&s, 0, 0), standoff.decide(&s, 0, 0));
    }
}
