//! Where a trained policy came from, for every policy kind (coordinated and
//! uncoordinated): the hashes of its inputs, its seed and the build.

use crate::model::config::Config;
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

/// Where a policy came from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Provenance {
    /// SHA-256 of the resolved config's TOML.
    pub config_hash: String,
    pub roll_library_hash: String,
    pub seed: u64,
    /// Version of the tandem crate that trained it (not part of the digest).
    pub crate_version: String,
}

impl Provenance {
    /// A policy trained by this build from `config` and the roll library
    /// whose content hash is `roll_library_hash`.
    pub fn of(config: &Config, roll_library_hash: &str) -> Provenance {
        Provenance {
            config_hash: config_hash(config),
            roll_library_hash: roll_library_hash.to_string(),
            seed: config.seed,
            crate_version: env!("CARGO_PKG_VERSION").to_string(),
        }
    }
}

/// SHA-256 of a config's canonical TOML.
pub fn config_hash(cfg: &Config) -> String {
    hex::encode(Sha256::digest(cfg.to_toml().as_bytes()))
}
