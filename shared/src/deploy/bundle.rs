//! The deployment bundle: one file with everything a controller needs on
//! the aircraft, no store and no config file beside it.
//!
//! ```text
//! TANDEMB\x01 | schema 1 (u32 LE) | postcard body | SHA-256 of all before
//! ```
//!
//! The body is the base policy's config (TOML: `Ts`, altitudes, airspeed,
//! the standoff fallback's parameters, and for rollout the models it
//! simulates), its provenance (the content hashes that name config and
//! roll library), the base policy's digest, the base itself (a fitted
//! `Q_0` as its own checksummed `.tdp` bytes, or the decoupled policy's
//! `pi_0` tables: it decides from its actions alone, so the values stay
//! behind), and for rollout its parameters and the roll library's CSV.
//! Loading checks the trailer, then every hash against what it names: the
//! config's hash, the roll library's content hash, the fitted policy's
//! provenance and digest.

use crate::model::config::Config;
use crate::model::provenance::{config_hash, Provenance};
use crate::model::roll::{RollIndex, RollLibrary, RollSet};
use crate::rmc::policy::{open_policy_file, DeployedPolicy, PolicyError};
use crate::store::codec::{self, Schema};
use crate::strategy::rollout::RolloutParams;
use crate::uncoordinated::{GridSpec, UncoordinatedPolicy};
use serde::{Deserialize, Serialize};

/// The bundle's magic (a `.tdp` starts `TANDEMD\x01`).
pub const MAGIC_BUNDLE: &[u8; 8] = b"TANDEMB\x01";
const BUNDLE_SCHEMA: Schema = Schema {
    number: 1,
    checksummed: true,
};

/// The decoupled policy's `pi_0` per altitude on its grid.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DecoupledActions {
    pub grid: GridSpec,
    /// Indexed like `config.uav.altitudes`.
    pub actions: [Vec<u8>; 2],
}

/// The policy a bundle flies, or rollout's base.
#[derive(Debug, Clone, PartialEq)]
pub enum BundleBase {
    Fitted(Box<DeployedPolicy>),
    Decoupled(DecoupledActions),
}

/// Rollout on the base: its parameters and the roll library it simulates.
#[derive(Debug, Clone)]
pub struct BundleRollout {
    pub params: RolloutParams,
    pub library: RollLibrary,
}

/// A verified deployment bundle.
#[derive(Debug, Clone)]
pub struct Bundle {
    /// The base policy's config: the runtime's parameters and the models.
    pub config: Config,
    pub provenance: Provenance,
    /// The base policy's content digest (`tandem policy show`).
    pub base_digest: String,
    pub base: BundleBase,
    pub rollout: Option<BundleRollout>,
}

#[derive(Serialize, Deserialize)]
enum BaseWire {
    /// The `.tdp` bytes (its own trailer and validation).
    Fitted(Vec<u8>),
    Decoupled(DecoupledActions),
}

#[derive(Serialize, Deserialize)]
struct RolloutWire {
    futures: u64,
    horizon: u64,
    threshold: f64,
    seed: u64,
    roll_library_csv: String,
}

#[derive(Serialize, Deserialize)]
struct BundleWire {
    config: String,
    provenance: Provenance,
    base_digest: String,
    base: BaseWire,
    rollout: Option<RolloutWire>,
}

/// What a deployment file holds: a bundle, or a `.tdp` (`Q_0` alone,
/// flown with the config it was trained with beside it).
#[derive(Debug, Clone)]
pub enum Loaded {
    Bundle(Box<Bundle>),
    Policy(Box<DeployedPolicy>),
}

fn invalid(m: String) -> PolicyError {
    PolicyError::Invalid(m)
}

impl Bundle {
    /// A fitted policy's bundle, with rollout on it if `rollout` is given.
    pub fn fitted(
        config: &Config,
        policy: DeployedPolicy,
        rollout: Option<BundleRollout>,
    ) -> Result<Self, PolicyError> {
        Self::checked(Bundle {
            config: config.clone(),
            provenance: policy.provenance.clone(),
            base_digest: policy.policy_digest.clone(),
            base: BundleBase::Fitted(Box::new(policy)),
            rollout,
        })
    }

    /// A decoupled (uncoordinated) policy's bundle: its actions alone.
    pub fn decoupled(p: &UncoordinatedPolicy, rollout: Option<BundleRollout>) -> Result<Self, PolicyError> {
        Self::checked(Bundle {
            config: p.config.clone(),
            provenance: p.provenance.clone(),
            base_digest: p.digest(),
            base: BundleBase::Decoupled(DecoupledActions {
                grid: p.grid.clone(),
                actions: [p.altitudes[0].actions.clone(), p.altitudes[1].actions.clone()],
            }),
            rollout,
        })
    }

    /// `fitted`, `decoupled`, `rollout(fitted)` or `rollout(decoupled)`.
    pub fn kind(&self) -> String {
        let base = match self.base {
            BundleBase::Fitted(_) => "fitted",
            BundleBase::Decoupled(_) => "decoupled",
        };
        match self.rollout {
            Some(_) => format!("rollout({base})"),
            None => base.to_string(),
        }
    }

    fn checked(b: Bundle) -> Result<Self, PolicyError> {
        b.validate()?;
        Ok(b)
    }

    /// Every hash against what it names; the tables against the config.
    fn validate(&self) -> Result<(), PolicyError> {
        let found = config_hash(&self.config);
        if found != self.provenance.config_hash {
            return Err(invalid(format!(
                "model hash mismatch: the embedded config hashes to {found}, the bundle names {}",
                self.provenance.config_hash
            )));
        }
        if self.provenance.seed != self.config.seed {
            return Err(invalid(format!(
                "the bundle's seed {} is not its config's {}",
                self.provenance.seed, self.config.seed
            )));
        }
        match &self.base {
            BundleBase::Fitted(d) => {
                if d.provenance != self.provenance {
                    return Err(invalid(format!(
                        "the fitted policy's provenance (config {}, roll library {}) is not the bundle's (config {}, roll library {})",
                        d.provenance.config_hash,
                        d.provenance.roll_library_hash,
                        self.provenance.config_hash,
                        self.provenance.roll_library_hash
                    )));
                }
                if d.policy_digest != self.base_digest {
                    return Err(invalid(format!(
                        "the fitted policy's digest {} is not the bundle's base digest {}",
                        d.policy_digest, self.base_digest
                    )));
                }
                if d.roll_set_deg != self.config.uav.roll_set_deg {
                    return Err(invalid("the fitted policy's roll set is not the config's".into()));
                }
            }
            BundleBase::Decoupled(a) => check_decoupled(a, &self.config)?,
        }
        if let Some(r) = &self.rollout {
            r.params
                .validate()
                .map_err(|e| invalid(format!("rollout parameters: {e}")))?;
            let found = r.library.content_hash();
            if found != self.provenance.roll_library_hash {
                return Err(invalid(format!(
                    "model hash mismatch: the embedded roll library's content hash is {found}, the bundle names {}",
                    self.provenance.roll_library_hash
                )));
            }
        }
        Ok(())
    }

    pub fn to_bytes(&self) -> Result<Vec<u8>, PolicyError> {
        let base = match &self.base {
            BundleBase::Fitted(d) => BaseWire::Fitted(d.to_bytes()?),
            BundleBase::Decoupled(a) => BaseWire::Decoupled(a.clone()),
        };
        let wire = BundleWire {
            config: self.config.to_toml(),
            provenance: self.provenance.clone(),
            base_digest: self.base_digest.clone(),
            base,
            rollout: self.rollout.as_ref().map(|r| RolloutWire {
                futures: r.params.futures as u64,
                horizon: r.params.horizon as u64,
                threshold: r.params.threshold,
                seed: r.params.seed,
                roll_library_csv: r.library.to_csv(),
            }),
        };
        Ok(codec::encode(MAGIC_BUNDLE, BUNDLE_SCHEMA, &wire)?)
    }

    /// Decodes (magic, schema, checksum first) and validates.
    pub fn from_bytes(bytes: &[u8]) -> Result<Self, PolicyError> {
        let w: BundleWire = codec::decode(MAGIC_BUNDLE, &[BUNDLE_SCHEMA], bytes)?;
        let config =
            Config::from_toml_str(&w.config, "the bundle's config").map_err(|e| invalid(e.to_string()))?;
        let base = match w.base {
            BaseWire::Fitted(b) => BundleBase::Fitted(Box::new(
                DeployedPolicy::from_bytes(&b).map_err(|e| invalid(format!("its fitted policy: {e}")))?,
            )),
            BaseWire::Decoupled(a) => BundleBase::Decoupled(a),
        };
        let rollout = match w.rollout {
            None => None,
            Some(r) => {
                let count = |n: u64, what: &str| {
                    usize::try_from(n)
                        .map_err(|_| invalid(format!("rollout {what} {n} does not fit this machine")))
                };
                let library =
                    RollLibrary::from_csv(&r.roll_library_csv, "the bundle's roll library", &config)
                        .map_err(|e| invalid(e.to_string()))?;
                Some(BundleRollout {
                    params: RolloutParams {
                        futures: count(r.futures, "futures")?,
                        horizon: count(r.horizon, "horizon")?,
                        threshold: r.threshold,
                        seed: r.seed,
                    },
                    library,
                })
            }
        };
        Self::checked(Bundle {
            config,
            provenance: w.provenance,
            base_digest: w.base_digest,
            base,
            rollout,
        })
    }
}

/// The decoupled tables against the config: its grid, one action per grid
/// state, each allowed from its state's roll.
fn check_decoupled(a: &DecoupledActions, cfg: &Config) -> Result<(), PolicyError> {
    let g = &a.grid;
    if *g != GridSpec::from_config(cfg) {
        return Err(invalid(
            "the decoupled policy's grid does not match the config's [uncoordinated] section".into(),
        ));
    }
    let rolls = RollSet::new(&g.roll_deg);
    let (n, plane) = (g.n_states(), g.plane());
    for (j, acts) in a.actions.iter().enumerate() {
        if acts.len() != n {
            return Err(invalid(format!(
                "the decoupled policy's altitude {j} has {} actions for {n} grid states",
                acts.len()
            )));
        }
        for (i, &u) in acts.iter().enumerate() {
            let ir = g.block_coords(i / plane).2 as RollIndex;
            if !rolls.is_allowed(ir, u) {
                return Err(invalid(format!(
                    "the decoupled policy's altitude {j}: action {u} of state {i} is not allowed from roll {ir}"
                )));
            }
        }
    }
    Ok(())
}

/// Reads a deployment file (a bundle or a `.tdp`) under the policy files'
/// size limit: the header first, so a file that is neither fails after 12
/// bytes. A schema-2 `.tdp` (no checksum) is refused unless
/// `accept_unchecked`. The one way the CLI and Python read one.
pub fn read_file(path: &std::path::Path, accept_unchecked: bool) -> Result<Loaded, PolicyError> {
    let (f, head) = open_policy_file(path)?;
    if head.len() >= 8 && head[..8] == MAGIC_BUNDLE[..] {
        let bytes = f.read_rest(head).map_err(|source| PolicyError::Read {
            path: path.display().to_string(),
            source,
        })?;
        return Ok(Loaded::Bundle(Box::new(Bundle::from_bytes(&bytes)?)));
    }
    let d = DeployedPolicy::read_opened(path, f, head, accept_unchecked)?;
    Ok(Loaded::Policy(Box::new(d)))
}
