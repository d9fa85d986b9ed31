//! The uncoordinated policy: `pi_0` and `V_0` per altitude, its file
//! format, digest and validation.

use super::{blob::*, context::*, grid::*};
use crate::model::config::Config;
use crate::model::provenance::Provenance;
use crate::model::roll::{RollIndex, RollSet};
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

/// `pi_0` and `V_0` of one altitude.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AltitudePolicy {
    /// Altitude above the target, m.
    pub altitude_m: f64,
    /// `pi_0` per grid state (roll index of the setpoint).
    pub actions: Vec<u8>,
    /// `V_0` per grid state, m^2 (diagnostics).
    pub values: Vec<f32>,
}

/// [`UncoordinatedPolicy`] as encoded, its config still TOML text (see
/// `policy::PolicyDataWire`: the config's error keeps its field).
#[derive(Deserialize)]
pub(super) struct UncoordinatedPolicyWire {
    provenance: Provenance,
    config: String,
    grid: GridSpec,
    horizon: usize,
    altitudes: [AltitudePolicy; 2],
}

/// The uncoordinated baseline: `pi_0` (and `V_0`) per altitude on the grid.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct UncoordinatedPolicy {
    pub provenance: Provenance,
    #[serde(with = "crate::model::config::as_toml")]
    pub config: Config,
    pub grid: GridSpec,
    pub horizon: usize,
    /// Indexed like `config.uav.altitudes`.
    pub altitudes: [AltitudePolicy; 2],
}

impl UncoordinatedPolicy {
    pub fn new(ctx: &UncoordinatedContext, altitudes: [AltitudePolicy; 2]) -> Self {
        UncoordinatedPolicy {
            provenance: Provenance::of(&ctx.config, &ctx.roll_library_hash),
            config: ctx.config.clone(),
            grid: ctx.grid.clone(),
            horizon: ctx.horizon,
            altitudes,
        }
    }

    /// SHA-256 of the content (config, roll library, seed, tables), never
    /// the crate version.
    pub fn digest(&self) -> String {
        let mut h = Sha256::new();
        h.update(b"tandem-uncoordinated-v1\0");
        h.update(self.config.to_toml().as_bytes());
        h.update(self.provenance.roll_library_hash.as_bytes());
        h.update(self.provenance.seed.to_le_bytes());
        for a in &self.altitudes {
            h.update(a.altitude_m.to_le_bytes());
            h.update((a.actions.len() as u64).to_le_bytes());
            h.update(&a.actions);
            for v in &a.values {
                h.update(v.to_bits().to_le_bytes());
            }
        }
        hex::encode(h.finalize())
    }

    pub fn to_bytes(&self) -> Result<Vec<u8>, UncoordinatedError> {
        encode_blob(MAGIC, self)
    }

    /// Decodes and validates: config, grid and horizon consistent with it,
    /// table sizes, every action allowed from its state's roll, finite values.
    pub fn from_bytes(bytes: &[u8]) -> Result<Self, UncoordinatedError> {
        let w: UncoordinatedPolicyWire = decode_blob(MAGIC, bytes)?;
        let p = UncoordinatedPolicy {
            config: Config::from_toml_str(&w.config, "embedded config")
                .map_err(|e| UncoordinatedError::Invalid(e.to_string()))?,
            provenance: w.provenance,
            grid: w.grid,
            horizon: w.horizon,
            altitudes: w.altitudes,
        };
        p.validate()?;
        Ok(p)
    }

    pub(super) fn validate(&self) -> Result<(), UncoordinatedError> {
        let bad = |m: String| Err(UncoordinatedError::Invalid(m));
        // The config was validated when its embedded text was parsed.
        if self.grid != GridSpec::from_config(&self.config) {
            return bad("grid does not match the config's [uncoordinated] section".into());
        }
        if self.horizon != self.config.uncoordinated_horizon() {
            return bad(format!(
                "horizon {} differs from the config's {}",
                self.horizon,
                self.config.uncoordinated_horizon()
            ));
        }
        let g = &self.grid;
        let rolls = RollSet::new(&g.roll_deg);
        let n = g.n_states();
        for (j, a) in self.altitudes.iter().enumerate() {
            if a.altitude_m != self.config.uav.altitudes[j] {
                return bad(format!(
                    "altitude {j} is {} m, the config says {} m",
                    a.altitude_m, self.config.uav.altitudes[j]
                ));
            }
            if a.actions.len() != n || a.values.len() != n {
                return bad(format!(
                    "altitude {j}: {} actions and {} values for {n} grid states",
                    a.actions.len(),
                    a.values.len()
                ));
            }
            if let Some(i) = a.values.iter().position(|v| !v.is_finite()) {
                return bad(format!("altitude {j}: value of state {i} is not finite"));
            }
            let plane = g.plane();
            for (i, &u) in a.actions.iter().enumerate() {
                let ir = g.block_coords(i / plane).2 as RollIndex;
                if !rolls.is_allowed(ir, u) {
                    return bad(format!(
                        "altitude {j}: action {u} of state {i} is not allowed from roll {ir}"
                    ));
                }
            }
        }
        Ok(())
    }
}
