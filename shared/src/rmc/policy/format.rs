//! The three policy files: [`PolicyData`] (every `Q_k`, to resume and
//! inspect), [`DeployedPolicy`] (`Q_0` alone, what a companion computer
//! loads) and [`StepBlob`] (one committed backward step), with their wire
//! types, the content digest, and building the [`Controller`] from a loaded
//! file. The top of the policy's files: a file is validated by building
//! what evaluates it.

use super::controller::Controller;
use super::evaluator::QEvaluator;
use super::schema::{decode, decode_policy, encode, encode_policy, PolicyError, LEGACY_SCHEMA};
use super::step_q::{check_decoupled, StepQ};
use crate::decoupled::{DecoupledValues, N_FEATURES};
use crate::model::config::Config;
use crate::model::provenance::Provenance;
use crate::regress::basis::N_BASIS;
use crate::regress::partition::PartitionSpec;
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use std::sync::Arc;

pub(super) const MAGIC_FULL: &[u8; 8] = b"TANDEMQ\x01";
pub(super) const MAGIC_DEPLOY: &[u8; 8] = b"TANDEMD\x01";

/// Largest policy file read (1 GiB): the paper's `Q_0` (512 cells, 25
/// roll pairs, 9 actions, 36 terms) is about 33 MB, so this holds 30
/// times that, while a wrong path (`/dev/zero`, a disk image) fails at
/// once instead of filling memory.
pub const MAX_POLICY_FILE_BYTES: u64 = 1 << 30;

/// One committed backward step: `Q_k` and its fit summary.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StepBlob {
    pub q: StepQ,
    pub summary: StepFitSummary,
}

const MAGIC_STEP: &[u8; 8] = b"TANDEMS\x01";

impl StepBlob {
    pub fn to_bytes(&self) -> Result<Vec<u8>, PolicyError> {
        encode(MAGIC_STEP, self)
    }

    /// Decodes and checks the shape against the job (`k`, roll pairs, cells).
    pub fn from_bytes(
        bytes: &[u8],
        k: usize,
        n_roll_pairs: usize,
        n_cells: usize,
    ) -> Result<Self, PolicyError> {
        let b: StepBlob = decode(MAGIC_STEP, bytes)?;
        if b.q.k != k || b.summary.k != k {
            return Err(PolicyError::Invalid(format!(
                "step blob holds Q_{}, expected Q_{k}",
                b.q.k
            )));
        }
        b.q.check(n_roll_pairs, n_cells, b.q.n_terms().max(N_BASIS))?;
        if ![N_BASIS, N_BASIS + N_FEATURES].contains(&b.q.n_terms()) {
            return Err(PolicyError::Invalid(format!(
                "Q_{k} has {} terms per action, expected {N_BASIS} or {}",
                b.q.n_terms(),
                N_BASIS + N_FEATURES
            )));
        }
        Ok(b)
    }
}

/// Summary of the fits of one backward step (diagnostics, not content).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StepFitSummary {
    pub k: usize,
    pub fits: usize,
    pub mean_r2: f64,
    pub min_r2: f64,
    pub mean_nnz: f64,
    pub mean_resid_sd: f64,
}

/// A trained policy: every `Q_k` with its inputs and provenance.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PolicyData {
    pub provenance: Provenance,
    #[serde(with = "crate::model::config::as_toml")]
    pub config: Config,
    pub partition: PartitionSpec,
    /// `steps[k]` is `Q_k`, for `k = 0..K`.
    pub steps: Vec<StepQ>,
    pub fit_summary: Vec<StepFitSummary>,
    /// `Q_unc` of step 0 when the job used decoupled-value features (what
    /// the controller needs; the other steps' tables stay a job input).
    /// Encoded after the rest, under schema 4.
    #[serde(skip)]
    pub decoupled: Option<Arc<DecoupledValues>>,
}

/// [`PolicyData`] as encoded, its config still TOML text: parsed apart,
/// the config's error names its field (postcard reduces an error raised
/// inside a `deserialize_with` to "Serde Deserialization Error").
#[derive(Deserialize)]
struct PolicyDataWire {
    provenance: Provenance,
    config: String,
    partition: PartitionSpec,
    steps: Vec<StepQ>,
    fit_summary: Vec<StepFitSummary>,
}

/// `Q_0` alone, for deployment.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DeployedPolicy {
    pub provenance: Provenance,
    /// Digest of the full policy this was exported from.
    pub policy_digest: String,
    pub roll_set_deg: Vec<f64>,
    pub symmetry: crate::model::config::Symmetry,
    pub partition: PartitionSpec,
    pub q0: StepQ,
    /// As [`PolicyData::decoupled`].
    #[serde(skip)]
    pub decoupled: Option<Arc<DecoupledValues>>,
}

fn read_error(path: &std::path::Path, source: crate::num::bounded::BoundedError) -> PolicyError {
    PolicyError::Read {
        path: path.display().to_string(),
        source,
    }
}

/// Opens a deployment file under [`MAX_POLICY_FILE_BYTES`] and reads its
/// 12-byte header (magic and schema; fewer bytes for a shorter file).
pub fn open_policy_file(
    path: &std::path::Path,
) -> Result<(crate::num::bounded::BoundedFile, Vec<u8>), PolicyError> {
    let mut f = crate::num::bounded::open(path, MAX_POLICY_FILE_BYTES).map_err(|e| read_error(path, e))?;
    let head = f.read_prefix(12).map_err(|e| read_error(path, e))?;
    Ok((f, head))
}

/// SHA-256 of a policy file's bytes, as `sha256sum` prints it: what
/// `tandem policy export` reports, to check a copy on the aircraft.
pub fn file_sha256(bytes: &[u8]) -> String {
    hex::encode(Sha256::digest(bytes))
}

impl PolicyData {
    /// The content digest: coefficients, config, roll library and seed,
    /// never job name, store, clock, thread count or crate version.
    pub fn digest(&self) -> String {
        let mut h = Sha256::new();
        h.update(b"tandem-policy-v1\0");
        h.update(self.config.to_toml().as_bytes());
        h.update(self.provenance.roll_library_hash.as_bytes());
        h.update(self.provenance.seed.to_le_bytes());
        for s in &self.steps {
            h.update((s.k as u64).to_le_bytes());
            for c in &s.coef {
                h.update(c.to_bits().to_le_bytes());
            }
        }
        hex::encode(h.finalize())
    }

    pub fn to_bytes(&self) -> Result<Vec<u8>, PolicyError> {
        encode_policy(MAGIC_FULL, self, self.decoupled.as_deref())
    }

    /// Decodes and validates (dimensions, finiteness, partition spec).
    pub fn from_bytes(bytes: &[u8]) -> Result<Self, PolicyError> {
        let (w, decoupled): (PolicyDataWire, _) = decode_policy(MAGIC_FULL, bytes)?;
        let p = PolicyData {
            config: Config::from_toml_str(&w.config, "embedded config")
                .map_err(|e| PolicyError::Invalid(e.to_string()))?,
            provenance: w.provenance,
            partition: w.partition,
            steps: w.steps,
            fit_summary: w.fit_summary,
            decoupled,
        };
        // The config was validated when its embedded text was parsed.
        if p.steps.len() != p.config.timing.horizon {
            return Err(PolicyError::Invalid(format!(
                "{} steps, config horizon is {}",
                p.steps.len(),
                p.config.timing.horizon
            )));
        }
        let ev = QEvaluator::new(&p.config, &p.partition)?;
        let nt = N_BASIS + crate::decoupled::n_features(&p.config.regression);
        for (k, s) in p.steps.iter().enumerate() {
            if s.k != k {
                return Err(PolicyError::Invalid(format!("step {k} is labelled Q_{}", s.k)));
            }
            s.check(ev.sym.roll_pairs().len(), ev.partition.n_cells(), nt)?;
        }
        check_decoupled(p.decoupled.as_ref(), nt, &p.config.uav.roll_set_deg)?;
        Ok(p)
    }

    /// `Q_0` with what it needs to decide.
    pub fn export(&self) -> DeployedPolicy {
        DeployedPolicy {
            provenance: self.provenance.clone(),
            policy_digest: self.digest(),
            roll_set_deg: self.config.uav.roll_set_deg.clone(),
            symmetry: self.config.regression.symmetry,
            partition: self.partition.clone(),
            q0: self.steps[0].clone(),
            decoupled: self.decoupled.clone(),
        }
    }
}

impl DeployedPolicy {
    pub fn to_bytes(&self) -> Result<Vec<u8>, PolicyError> {
        encode_policy(MAGIC_DEPLOY, self, self.decoupled.as_deref())
    }

    /// Reads and validates a `.tdp` with a size limit: its header is read
    /// and checked first, so a file that is not a policy (`/dev/zero`, a
    /// disk image) fails after 12 bytes, and a schema-2 file (no
    /// checksum) is refused unless `accept_unchecked`. (The CLI and
    /// Python read deployment files through `deploy::read_file`, which
    /// also takes bundles and ends here for a `.tdp`.)
    pub fn read_file(path: &std::path::Path, accept_unchecked: bool) -> Result<Self, PolicyError> {
        let (f, head) = open_policy_file(path)?;
        Self::read_opened(path, f, head, accept_unchecked)
    }

    /// The rest of a file [`open_policy_file`] opened, as [`read_file`](Self::read_file).
    pub fn read_opened(
        path: &std::path::Path,
        f: crate::num::bounded::BoundedFile,
        head: Vec<u8>,
        accept_unchecked: bool,
    ) -> Result<Self, PolicyError> {
        if head.len() < 12 || head[..8] != MAGIC_DEPLOY[..] {
            return Err(PolicyError::Magic);
        }
        let schema = u32::from_le_bytes([head[8], head[9], head[10], head[11]]);
        if schema == LEGACY_SCHEMA && !accept_unchecked {
            return Err(PolicyError::Unchecked {
                path: path.display().to_string(),
            });
        }
        let bytes = f.read_rest(head).map_err(|source| read_error(path, source))?;
        Self::from_bytes(&bytes)
    }

    pub fn from_bytes(bytes: &[u8]) -> Result<Self, PolicyError> {
        let (mut p, decoupled): (DeployedPolicy, _) = decode_policy(MAGIC_DEPLOY, bytes)?;
        p.decoupled = decoupled;
        // Validate by building the controller once.
        Controller::from_deployed(&p)?;
        Ok(p)
    }
}

// Building the controller from a loaded file lives with the file types:
// the controller's own file then names none of them, and
// `DeployedPolicy::from_bytes` validates by building one without a circle.
impl Controller {
    pub fn from_policy(p: &PolicyData) -> Result<Self, PolicyError> {
        let ev = QEvaluator::new(&p.config, &p.partition)?;
        let q0 = p
            .steps
            .first()
            .cloned()
            .ok_or_else(|| PolicyError::Invalid("no Q_0".into()))?;
        Self::paired(ev, q0, p.decoupled.clone())
    }

    pub fn from_deployed(p: &DeployedPolicy) -> Result<Self, PolicyError> {
        let ev = QEvaluator::from_parts(&p.roll_set_deg, p.symmetry, &p.partition)?;
        Self::paired(ev, p.q0.clone(), p.decoupled.clone())
    }
}
