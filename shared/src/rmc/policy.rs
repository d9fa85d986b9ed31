//! Q-functions, the policy format, and the real-time controller.
//!
//! `Q_k(z, u)` is stored per (kept roll pair, cell, action slot) as 36 raw
//! quadratic coefficients. Evaluation (SPEC 6): canonicalise the state,
//! descend the k-d partition, clamp `chi` into the cell's box (never
//! extrapolate a quadratic), evaluate, take the argmin over `U(r1) x U(r2)`,
//! map the action back.
//!
//! Files: `PolicyData` (every `Q_k`, needed to resume and to inspect) and
//! `DeployedPolicy` (`Q_0` alone, what a companion computer loads). Both are
//! a magic header, a schema number and a postcard body; the content digest
//! (SHA-256) covers coefficients, config, roll library and seed only.

use crate::decoupled::{DecoupledValues, N_FEATURES};
use crate::model::config::Config;
use crate::model::kernel::StateBatch;
pub use crate::model::provenance::{config_hash, Provenance};
use crate::model::roll::{RollIndex, RollSet};
use crate::model::state::{JointAction, RollPair, State, UavRel};
use crate::regress::basis::{quadratic_basis_lanes, N_BASIS, N_CHI};
use crate::regress::partition::{Partition, PartitionSpec, NO_CELL};
use crate::regress::symmetry::{Symmetries, SymmetryMap};
use crate::store::codec::{self, CodecError, Schema};
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use std::sync::Arc;

/// Version of the policy file schema; bump on any incompatible change
/// (2: the config is embedded as TOML text, so new config fields stay
/// readable; 3: a SHA-256 of everything before it ends the file, so a
/// flipped bit anywhere is refused on load, not flown).
pub const POLICY_SCHEMA: u32 = 3;
/// The last schema without the checksum trailer: still read (files and
/// stores written before it), unchecked beyond decoding and validation.
const LEGACY_SCHEMA: u32 = 2;
/// Schema 3 followed by the decoupled-value tables of `Q_0` (SPEC 6.1):
/// written only by policies that use them, so every other policy file
/// keeps its schema-3 bytes.
const DECOUPLED_SCHEMA: Schema = Schema {
    number: 4,
    checksummed: true,
};
/// Length of the SHA-256 trailer.
/// Joint action slots per roll pair: `(u1 - r1 + 1) * 3 + (u2 - r2 + 1)`.
pub const ACTION_SLOTS: usize = 9;

const MAGIC_FULL: &[u8; 8] = b"TANDEMQ\x01";
const MAGIC_DEPLOY: &[u8; 8] = b"TANDEMD\x01";

/// The slot of action `a` from roll pair `rp` (`a` must be allowed).
#[inline(always)]
pub fn action_slot(rp: RollPair, a: JointAction) -> usize {
    (a.0[0] as usize + 1 - rp.0[0] as usize) * 3 + (a.0[1] as usize + 1 - rp.0[1] as usize)
}

/// The action in `slot` from `rp`, if it is allowed.
#[inline(always)]
pub fn slot_action(rolls: &RollSet, rp: RollPair, slot: usize) -> Option<JointAction> {
    let u1 = rp.0[0] as i32 + (slot / 3) as i32 - 1;
    let u2 = rp.0[1] as i32 + (slot % 3) as i32 - 1;
    let n = rolls.len() as i32;
    (u1 >= 0 && u1 < n && u2 >= 0 && u2 < n).then_some(JointAction([u1 as RollIndex, u2 as RollIndex]))
}

/// Bit `slot` set when [`slot_action`] of `slot` from `rp` is allowed: the
/// argmin's filter as one mask per state instead of nine range checks.
#[inline(always)]
fn allowed_slots(rolls: &RollSet, rp: RollPair) -> u16 {
    // Bit `d` of a side: offset `d` allowed for that UAV ([`allowed_span`]).
    let side = |r: RollIndex| -> u16 {
        let (first, count) = allowed_span(rolls, r);
        ((1u16 << count) - 1) << first
    };
    let (rows, cols) = (side(rp.0[0]), side(rp.0[1]));
    let mut m = 0u16;
    for row in 0..3 {
        if rows >> row & 1 == 1 {
            m |= cols << (3 * row);
        }
    }
    m
}

/// The lowest slot of minimal value among the `allowed` ones (NaN never
/// wins; `usize::MAX` when none is finite and below infinity).
#[inline(always)]
fn argmin_allowed(acc: &[f64; ACTION_SLOTS], allowed: u16) -> (usize, f64) {
    // Branch-free (selects, not jumps): which slot wins is data-dependent
    // and mispredicted often enough to cost 7% of a training run.
    let (mut bs, mut bv) = (usize::MAX, f64::INFINITY);
    for (slot, &v) in acc.iter().enumerate() {
        let take = (v < bv) & (allowed >> slot & 1 == 1);
        bs = if take { slot } else { bs };
        bv = if take { v } else { bv };
    }
    (bs, bv)
}

/// [`argmin_allowed`] of four states at once, `sums[slot][state]`: the
/// same choice per state, as 4-lane bit selects (one state at a time, the
/// nine slots' scalar selects were 5% of a training run; written with
/// masks because the compiler leaves boolean selects scalar here). An
/// unallowed slot competes as `+inf`, which never beats the running
/// minimum (it starts at `+inf`), exactly as a skipped slot; the value kept
/// is the slot's own.
#[inline(always)]
fn argmin_allowed4(sums: &[[f64; 4]; ACTION_SLOTS], allowed: [u16; 4]) -> [(usize, f64); 4] {
    let select = |m: u64, a: f64, b: f64| f64::from_bits((a.to_bits() & m) | (b.to_bits() & !m));
    let allowed = allowed.map(u64::from);
    let inf = f64::INFINITY;
    let (mut bs, mut bc, mut bv) = ([u64::MAX; 4], [inf; 4], [inf; 4]);
    for (slot, v) in sums.iter().enumerate() {
        let ok: [u64; 4] = std::array::from_fn(|t| 0u64.wrapping_sub((allowed[t] >> slot) & 1));
        let c: [f64; 4] = std::array::from_fn(|t| select(ok[t], v[t], inf));
        let take: [u64; 4] = std::array::from_fn(|t| 0u64.wrapping_sub((c[t] < bc[t]) as u64));
        for t in 0..4 {
            bc[t] = select(take[t], c[t], bc[t]);
            bv[t] = select(take[t], v[t], bv[t]);
            bs[t] = (slot as u64 & take[t]) | (bs[t] & !take[t]);
        }
    }
    std::array::from_fn(|t| (usize::try_from(bs[t]).unwrap_or(usize::MAX), bv[t]))
}

/// The allowed offsets `d = u - r + 1` of one UAV at roll `r`, as
/// `(first, count)`: `d = 0` needs a roll below, `d = 2` one above.
#[inline(always)]
fn allowed_span(rolls: &RollSet, r: RollIndex) -> (usize, usize) {
    let first = usize::from(r == 0);
    let end: usize = if (r as usize + 1) < rolls.len() { 3 } else { 2 };
    (first, end.saturating_sub(first))
}

/// Four states' sums of the slots `d1 * 3 + d2` with `d1` in
/// `A1..A1 + N1` and `d2` in `A2..A2 + N2`, term by term in the block's
/// order (each sum's order of operations is that of the nine-slot loop;
/// the other slots are not touched). Constant spans, so each case is
/// unrolled with its sums in registers.
#[inline(always)]
fn mac4<const A1: usize, const N1: usize, const A2: usize, const N2: usize>(
    bt: &[[f64; 4]; N_BASIS],
    block: &[f64],
    sums: &mut [[f64; 4]; ACTION_SLOTS],
) {
    for (bv, row) in bt.iter().zip(block.chunks_exact(ACTION_SLOTS)) {
        for d1 in A1..A1 + N1 {
            for d2 in A2..A2 + N2 {
                let s = d1 * 3 + d2;
                let r = row[s];
                for t in 0..4 {
                    sums[s][t] += r * bv[t];
                }
            }
        }
    }
}

/// The basis sums of the allowed slots of roll pair `rp` for four states
/// of one block (basis `bt` by (term, state)): a UAV at an end of the roll
/// set has two actions, not three, so a block at an end needs six or four
/// of the nine sums. Unallowed sums are left as they are; the argmin masks
/// them.
#[inline(always)]
fn mac4_allowed(
    rolls: &RollSet,
    rp: RollPair,
    bt: &[[f64; 4]; N_BASIS],
    block: &[f64],
    sums: &mut [[f64; 4]; ACTION_SLOTS],
) {
    match (allowed_span(rolls, rp.0[0]), allowed_span(rolls, rp.0[1])) {
        ((0, 3), (0, 3)) => mac4::<0, 3, 0, 3>(bt, block, sums),
        ((0, 3), (1, 2)) => mac4::<0, 3, 1, 2>(bt, block, sums),
        ((0, 3), (0, 2)) => mac4::<0, 3, 0, 2>(bt, block, sums),
        ((1, 2), (0, 3)) => mac4::<1, 2, 0, 3>(bt, block, sums),
        ((1, 2), (1, 2)) => mac4::<1, 2, 1, 2>(bt, block, sums),
        ((1, 2), (0, 2)) => mac4::<1, 2, 0, 2>(bt, block, sums),
        ((0, 2), (0, 3)) => mac4::<0, 2, 0, 3>(bt, block, sums),
        ((0, 2), (1, 2)) => mac4::<0, 2, 1, 2>(bt, block, sums),
        ((0, 2), (0, 2)) => mac4::<0, 2, 0, 2>(bt, block, sums),
        // A one-roll set: every slot, of which the argmin keeps one.
        _ => mac4::<0, 3, 0, 3>(bt, block, sums),
    }
}

/// Coefficients of one `Q_k` for every kept roll pair, cell and action slot.
/// Unallowed slots hold zeros and are never evaluated.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StepQ {
    pub k: usize,
    pub n_roll_pairs: usize,
    pub n_cells: usize,
    /// Index `((roll_pair * n_cells + cell) * n_terms + term) * ACTION_SLOTS + slot`:
    /// the 9 slots of one term are adjacent, so an argmin evaluates all
    /// actions in one pass with independent accumulators (vectorisable, and
    /// each slot's sum keeps its term order, so the bits do not change).
    /// Terms are the 36 basis functions, then the decoupled-value features
    /// when the job has them (SPEC 6.1): `n_terms` is 36 or 38, read off
    /// the length.
    pub coef: Vec<f64>,
}

impl StepQ {
    pub fn zeros(k: usize, n_roll_pairs: usize, n_cells: usize) -> Self {
        Self::zeros_with(k, n_roll_pairs, n_cells, N_BASIS)
    }

    /// Zeros with `n_terms` terms per slot (36, or 38 with features).
    pub fn zeros_with(k: usize, n_roll_pairs: usize, n_cells: usize, n_terms: usize) -> Self {
        StepQ {
            k,
            n_roll_pairs,
            n_cells,
            coef: vec![0.0; n_roll_pairs * n_cells * ACTION_SLOTS * n_terms],
        }
    }

    /// Terms per (roll pair, cell, slot): 36 basis functions, plus the
    /// features of a job that has them.
    #[inline(always)]
    pub fn n_terms(&self) -> usize {
        match self.n_roll_pairs * self.n_cells * ACTION_SLOTS {
            0 => N_BASIS,
            per => self.coef.len() / per,
        }
    }

    /// Block `b = roll pair index * n_cells + cell`: `nt x ACTION_SLOTS`,
    /// with `nt = self.n_terms()` (a division, so hot loops pass it in).
    #[inline(always)]
    fn block_at(&self, b: usize, nt: usize) -> &[f64] {
        let len = nt * ACTION_SLOTS;
        &self.coef[b * len..(b + 1) * len]
    }

    /// The block of one (roll pair, cell).
    #[inline(always)]
    fn block(&self, rp: usize, cell: usize) -> &[f64] {
        self.block_at(rp * self.n_cells + cell, self.n_terms())
    }

    /// Sets one (roll pair, cell, slot): the basis coefficients, then the
    /// feature coefficients (`c.len() == n_terms`).
    pub fn set(&mut self, rp: usize, cell: usize, slot: usize, c: &[f64]) {
        let nt = self.n_terms();
        let o = (rp * self.n_cells + cell) * nt * ACTION_SLOTS;
        for (i, v) in c.iter().take(nt).enumerate() {
            self.coef[o + i * ACTION_SLOTS + slot] = *v;
        }
    }

    /// The 36 raw basis coefficients of one (roll pair, cell, slot).
    pub fn get(&self, rp: usize, cell: usize, slot: usize) -> [f64; N_BASIS] {
        let b = self.block(rp, cell);
        std::array::from_fn(|i| b[i * ACTION_SLOTS + slot])
    }

    fn check(&self, n_roll_pairs: usize, n_cells: usize, n_terms: usize) -> Result<(), PolicyError> {
        if self.n_roll_pairs != n_roll_pairs || self.n_cells != n_cells {
            return Err(PolicyError::Invalid(format!(
                "Q_{} has {} roll pairs x {} cells, expected {n_roll_pairs} x {n_cells}",
                self.k, self.n_roll_pairs, self.n_cells
            )));
        }
        if self.coef.len() != n_roll_pairs * n_cells * ACTION_SLOTS * n_terms {
            return Err(PolicyError::Invalid(format!(
                "Q_{} has {} coefficients, expected {}",
                self.k,
                self.coef.len(),
                n_roll_pairs * n_cells * ACTION_SLOTS * n_terms
            )));
        }
        if let Some(i) = self.coef.iter().position(|c| !c.is_finite()) {
            return Err(PolicyError::Invalid(format!(
                "Q_{} coefficient {i} is not finite",
                self.k
            )));
        }
        Ok(())
    }
}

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

/// A policy problem: format, version, or content.
#[derive(Debug, thiserror::Error)]
pub enum PolicyError {
    #[error("not a tandem policy file (bad magic header)")]
    Magic,
    #[error("policy schema {found} is not supported (this build reads schema {POLICY_SCHEMA})")]
    Schema { found: u32 },
    #[error("policy file is truncated or corrupt: {0}")]
    Decode(String),
    #[error("policy file is corrupt: its SHA-256 checksum does not match its content")]
    Checksum,
    #[error("policy content is invalid: {0}")]
    Invalid(String),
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

/// The schemas a policy file is read in: 3 (checksummed) and legacy 2.
const READABLE: [Schema; 2] = [
    Schema {
        number: POLICY_SCHEMA,
        checksummed: true,
    },
    Schema {
        number: LEGACY_SCHEMA,
        checksummed: false,
    },
];

impl From<CodecError> for PolicyError {
    fn from(e: CodecError) -> Self {
        match e {
            CodecError::Magic => PolicyError::Magic,
            CodecError::Schema { found } => PolicyError::Schema { found },
            CodecError::Checksum => PolicyError::Checksum,
            CodecError::Decode(m) => PolicyError::Decode(m),
        }
    }
}

pub(crate) fn encode<T: Serialize>(magic: &[u8; 8], v: &T) -> Result<Vec<u8>, PolicyError> {
    Ok(codec::encode(magic, READABLE[0], v)?)
}

pub(crate) fn decode<T: for<'de> Deserialize<'de>>(magic: &[u8; 8], bytes: &[u8]) -> Result<T, PolicyError> {
    Ok(codec::decode(magic, &READABLE, bytes)?)
}

/// A policy file's body with its decoupled-value tables, if any: schema 4
/// is the schema-3 body followed by the tables.
fn encode_policy<T: Serialize>(
    magic: &[u8; 8],
    v: &T,
    decoupled: Option<&DecoupledValues>,
) -> Result<Vec<u8>, PolicyError> {
    match decoupled {
        None => encode(magic, v),
        Some(d) => Ok(codec::encode(magic, DECOUPLED_SCHEMA, &(v, d))?),
    }
}

fn decode_policy<T: for<'de> Deserialize<'de>>(
    magic: &[u8; 8],
    bytes: &[u8],
) -> Result<(T, Option<Arc<DecoupledValues>>), PolicyError> {
    match codec::decode::<T>(magic, &READABLE, bytes) {
        Ok(v) => Ok((v, None)),
        Err(CodecError::Schema { found }) if found == DECOUPLED_SCHEMA.number => {
            let (v, d): (T, DecoupledValues) = codec::decode(magic, &[DECOUPLED_SCHEMA], bytes)?;
            Ok((v, Some(Arc::new(d))))
        }
        Err(e) => Err(e.into()),
    }
}

/// The decoupled-value tables a policy of `n_terms` terms per action
/// needs: none for 36, step 0's for 38.
fn check_decoupled(
    d: Option<&Arc<DecoupledValues>>,
    n_terms: usize,
    roll_set_deg: &[f64],
) -> Result<(), PolicyError> {
    match (n_terms, d) {
        (N_BASIS, None) => Ok(()),
        (N_BASIS, Some(_)) => Err(PolicyError::Invalid(
            "decoupled-value tables in a policy without decoupled-value features".into(),
        )),
        (t, Some(d)) if t == N_BASIS + N_FEATURES => {
            if !d.covers(0) || d.tables.len() != 1 {
                return Err(PolicyError::Invalid(
                    "the decoupled-value tables are not those of Q_0 alone".into(),
                ));
            }
            d.check_grid(roll_set_deg, 1)
                .map_err(|e| PolicyError::Invalid(e.to_string()))
        }
        (t, None) if t == N_BASIS + N_FEATURES => Err(PolicyError::Invalid(
            "a policy with decoupled-value features carries no decoupled-value tables".into(),
        )),
        (t, _) => Err(PolicyError::Invalid(format!(
            "{t} terms per action, expected {N_BASIS} or {}",
            N_BASIS + N_FEATURES
        ))),
    }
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

    pub fn from_bytes(bytes: &[u8]) -> Result<Self, PolicyError> {
        let (mut p, decoupled): (DeployedPolicy, _) = decode_policy(MAGIC_DEPLOY, bytes)?;
        p.decoupled = decoupled;
        // Validate by building the controller once.
        Controller::from_deployed(&p)?;
        Ok(p)
    }
}

/// What evaluating any `Q_k` needs: the partition, the symmetries, the rolls.
#[derive(Debug, Clone)]
pub struct QEvaluator {
    pub rolls: RollSet,
    pub sym: Symmetries,
    pub partition: Partition,
    /// The decoupled-value tables of a job or policy with features (SPEC
    /// 6.1); `Q_k` with 38 terms per action reads step `k`'s.
    pub decoupled: Option<Arc<DecoupledValues>>,
}

impl QEvaluator {
    pub fn new(cfg: &Config, spec: &PartitionSpec) -> Result<Self, PolicyError> {
        Self::from_parts(&cfg.uav.roll_set_deg, cfg.regression.symmetry, spec)
    }

    fn from_parts(
        roll_deg: &[f64],
        mode: crate::model::config::Symmetry,
        spec: &PartitionSpec,
    ) -> Result<Self, PolicyError> {
        let rolls = RollSet::new(roll_deg);
        let partition =
            Partition::from_spec(spec.clone()).map_err(|e| PolicyError::Invalid(e.to_string()))?;
        Ok(QEvaluator {
            sym: Symmetries::new(mode, &rolls),
            rolls,
            partition,
            decoupled: None,
        })
    }

    /// The evaluator with decoupled-value tables.
    pub fn with_decoupled(mut self, d: Option<Arc<DecoupledValues>>) -> Self {
        self.decoupled = d;
        self
    }

    pub fn with_partition(cfg: &Config, partition: Partition) -> Self {
        let rolls = RollSet::from_config(cfg);
        QEvaluator {
            sym: Symmetries::new(cfg.regression.symmetry, &rolls),
            rolls,
            partition,
            decoupled: None,
        }
    }

    /// [`Self::decide`] for every state of a batch (the training hot loop),
    /// compiled for AVX2 where the CPU has it; same bits either way (Rust
    /// never fuses multiply-adds on its own).
    pub fn decide_all(&self, q: &StepQ, batch: &StateBatch, out: &mut [JointAction]) {
        dispatch_avx2!(
            self.decide_all_avx2(q, batch, out),
            self.decide_all_portable(q, batch, out)
        )
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    unsafe fn decide_all_avx2(&self, q: &StepQ, batch: &StateBatch, out: &mut [JointAction]) {
        self.decide_all_portable(q, batch, out)
    }

    /// Evaluates the states grouped by Q block: a task's states cluster in
    /// a few (roll pair, cell) blocks, so grouping turns most 2.6 KB block
    /// fetches into cache hits. The grouping is a counting sort (linear; a
    /// comparison sort of the keys was 4% of a training run) into
    /// per-thread scratch, so a call allocates nothing. The states are
    /// located in passes (canonical forms, then the partition level by
    /// level, see [`Partition::cells_of`]), and a group of four
    /// clamps into its one cell's box as it is evaluated. Each state's
    /// arithmetic is unchanged, so the decisions are exactly those of
    /// [`Self::decide`].
    #[inline(always)]
    fn decide_all_portable(&self, q: &StepQ, batch: &StateBatch, out: &mut [JointAction]) {
        let n = out.len().min(batch.len());
        let fk = self.feature_step(q);
        // Once per batch: the term count is a division, the loop per state.
        let nt = q.n_terms();
        // Taken out of the thread-local rather than used inside `with`: a
        // closure there is compiled without this function's AVX2 (measured
        // 20% slower decisions).
        let mut scratch = DECIDE_SCRATCH.take();
        {
            let sc = &mut scratch;
            // Sized first and written by index. Not cleared first: every
            // entry is written below, and clearing made each resize a
            // memset of the whole batch.
            sc.chi.resize(n, [0.0; N_CHI]);
            sc.maps.resize(n, SymmetryMap::Identity);
            sc.rps.resize(n, RollPair([0, 0]));
            sc.rpi.resize(n, NO_CELL);
            {
                let chi = &mut sc.chi[..n];
                let (maps, rps, rpi) = (&mut sc.maps[..n], &mut sc.rps[..n], &mut sc.rpi[..n]);
                for i in 0..n {
                    let (c, map) = self.sym.canonicalize(&batch.get(i));
                    chi[i] = c.chi();
                    let rp = c.roll_pair();
                    maps[i] = map;
                    rps[i] = rp;
                    rpi[i] = self.sym.roll_pair_index(rp).map_or(NO_CELL, |r| r as u32);
                }
            }
            self.partition.cells_of(&sc.chi[..n], &mut sc.cells);
            // Blocks, then one bucket for states outside the tables.
            // Canonical states always have a kept roll pair and a kept cell.
            let outside = (q.n_roll_pairs * q.n_cells) as u32;
            let n_cells = self.partition.n_cells();
            sc.keys.clear();
            sc.keys.extend(sc.rpi.iter().zip(&sc.cells).map(|(&r, &c)| {
                if r == NO_CELL || c == NO_CELL {
                    outside
                } else {
                    (r as usize * n_cells + c as usize).min(outside as usize) as u32
                }
            }));
            sc.feat.clear();
            if let (Some(k), Some(d)) = (fk, &self.decoupled) {
                for i in 0..n {
                    let mut feat = [[0.0; 3]; N_FEATURES];
                    if sc.keys[i] != outside {
                        let (rp, map, x) = (sc.rps[i], sc.maps[i], &sc.chi[i]);
                        for (j, f) in feat.iter_mut().enumerate() {
                            let u = UavRel {
                                x: x[3 * j],
                                y: x[3 * j + 1],
                                psi: x[3 * j + 2],
                                roll: rp.0[j],
                            };
                            *f = Self::feature(d, k, map, j, &u, x[6]);
                        }
                    }
                    sc.feat.push(feat);
                }
            }
            // Counting sort over the blocks the batch touches (the
            // evaluation order does not change any state's bits): zeroing
            // and prefix-summing every block's counter (2,400 on quick,
            // 4,800 on paper) in each call was 3% of the decisions.
            // `count` is all zeros between calls.
            sc.count.resize(sc.count.len().max(outside as usize + 1), 0);
            sc.touched.clear();
            for &k in &sc.keys {
                let c = &mut sc.count[k as usize];
                if *c == 0 {
                    sc.touched.push(k);
                }
                *c += 1;
            }
            // In block order: coefficient blocks in address order ran 5%
            // faster than in order of first appearance.
            sc.touched.sort_unstable();
            let mut offset = 0;
            for &k in &sc.touched {
                let c = &mut sc.count[k as usize];
                (*c, offset) = (offset, offset + *c);
            }
            // Every entry is written (a permutation of 0..n).
            sc.order.resize(n, 0);
            for (i, &k) in sc.keys.iter().enumerate() {
                let p = &mut sc.count[k as usize];
                sc.order[*p as usize] = i as u32;
                *p += 1;
            }
            // After the scatter each counter is its run's end.
            sc.ends.clear();
            for &k in &sc.touched {
                sc.ends.push(sc.count[k as usize]);
                sc.count[k as usize] = 0;
            }
            const NO_FEAT: [[f64; 3]; N_FEATURES] = [[0.0; 3]; N_FEATURES];
            let feat = |i: usize| sc.feat.get(i).unwrap_or(&NO_FEAT);
            // Runs of one block, four states at a time: one state's nine
            // sums are a chain of 36 dependent adds (latency-bound); four
            // states' chains interleave. Each (state, slot) sum keeps its
            // term order, so the bits are those of `evaluate`.
            let mut j = 0;
            for (b, &key) in sc.touched.iter().enumerate() {
                let end = sc.ends[b] as usize;
                // The next block's coefficients, while this one is
                // evaluated: a block's first lines were misses.
                if let Some(&next) = sc.touched.get(b + 1) {
                    if next != outside {
                        prefetch(q.block_at(next as usize, nt));
                    }
                }
                if key == outside {
                    for &i in &sc.order[j..end] {
                        let i = i as usize;
                        out[i] = JointAction([batch.r1[i], batch.r2[i]]);
                    }
                    j = end;
                    continue;
                }
                let i0 = sc.order[j] as usize;
                let (block, rp) = (key as usize, sc.rps[i0]);
                let bx = self.partition.cell_box(sc.cells[i0]);
                // Explicit loops, not `array::map`: that stayed a call,
                // compiled without this function's AVX2.
                while j + 4 <= end {
                    let o = &sc.order[j..j + 4];
                    let idx = [o[0] as usize, o[1] as usize, o[2] as usize, o[3] as usize];
                    // Transposed (coordinate, state): the basis is built in lanes.
                    let rows = [&sc.chi[idx[0]], &sc.chi[idx[1]], &sc.chi[idx[2]], &sc.chi[idx[3]]];
                    let mut xt = [[0.0; 4]; N_CHI];
                    for (c, x) in xt.iter_mut().enumerate() {
                        let (lo, hi) = (bx.lo[c], bx.hi[c]);
                        for t in 0..4 {
                            x[t] = rows[t][c].max(lo).min(hi);
                        }
                    }
                    let f = [feat(idx[0]), feat(idx[1]), feat(idx[2]), feat(idx[3])];
                    let best = self.evaluate4(q, nt, block, rp, &xt, f);
                    for t in 0..4 {
                        out[idx[t]] = self.finish(sc.maps[idx[t]], rp, best[t]).0;
                    }
                    j += 4;
                }
                for &i in &sc.order[j..end] {
                    sc.left.push((i, bx.clamp(&sc.chi[i as usize])));
                }
                j = end;
                // The leftovers two at a time, now, while this block and
                // the one before it are in cache (at the end of the batch
                // they were cold); an odd one waits for the next block's.
                let mut p = 0;
                while p + 2 <= sc.left.len() {
                    let (a, b) = (&sc.left[p], &sc.left[p + 1]);
                    let (i, k) = (a.0 as usize, b.0 as usize);
                    let best = self.evaluate(
                        q,
                        nt,
                        [sc.keys[i] as usize, sc.keys[k] as usize],
                        [sc.rps[i], sc.rps[k]],
                        [&a.1, &b.1],
                        [feat(i), feat(k)],
                    );
                    out[i] = self.finish(sc.maps[i], sc.rps[i], best[0]).0;
                    out[k] = self.finish(sc.maps[k], sc.rps[k], best[1]).0;
                    p += 2;
                }
                sc.left.drain(..p);
            }
            if let [(i, x)] = sc.left[..] {
                let i = i as usize;
                let best = self.evaluate(q, nt, [sc.keys[i] as usize], [sc.rps[i]], [&x], [feat(i)]);
                out[i] = self.finish(sc.maps[i], sc.rps[i], best[0]).0;
            }
            sc.left.clear();
        }
        DECIDE_SCRATCH.set(scratch);
    }

    /// `Q` of all nine slots of `S` states of any blocks (clamped points
    /// `xs`), with the nine slots of a state as lanes: each term is a row
    /// of nine coefficients times one basis value. One state's nine sums in
    /// scalar form are nine chains of 36 dependent adds; as lanes they are
    /// two vectors and a scalar, and two states' chains interleave. Each
    /// (state, slot) sum keeps its order of operations (basis terms, then
    /// feature terms), as in `evaluate4`; unallowed slots are summed too,
    /// and their sums are never read.
    #[inline(always)]
    fn values<const S: usize>(
        &self,
        q: &StepQ,
        nt: usize,
        blocks: [usize; S],
        xs: [&[f64; N_CHI]; S],
        feat: [&[[f64; 3]; N_FEATURES]; S],
    ) -> [[f64; ACTION_SLOTS]; S] {
        let mut xt = [[0.0; S]; N_CHI];
        for (c, l) in xt.iter_mut().enumerate() {
            for s in 0..S {
                l[s] = xs[s][c];
            }
        }
        let mut bt = [[0.0; S]; N_BASIS];
        quadratic_basis_lanes(&xt, &mut bt);
        let mut coef: [&[f64]; S] = [&[]; S];
        for s in 0..S {
            coef[s] = q.block_at(blocks[s], nt);
        }
        // Slots 0..4 and 4..8 as two 4-lane vectors, slot 8 alone.
        let (mut lo, mut hi, mut last) = ([[0.0f64; 4]; S], [[0.0f64; 4]; S], [0.0f64; S]);
        for (i, b) in bt.iter().enumerate() {
            for s in 0..S {
                let row = &coef[s][i * ACTION_SLOTS..(i + 1) * ACTION_SLOTS];
                let (r0, r1) = (&row[..4], &row[4..8]);
                for t in 0..4 {
                    lo[s][t] += r0[t] * b[s];
                    hi[s][t] += r1[t] * b[s];
                }
                last[s] += row[8] * b[s];
            }
        }
        let mut acc = [[0.0f64; ACTION_SLOTS]; S];
        for s in 0..S {
            acc[s][..4].copy_from_slice(&lo[s]);
            acc[s][4..8].copy_from_slice(&hi[s]);
            acc[s][8] = last[s];
            if nt > N_BASIS {
                let mut lanes = [[0.0; 1]; ACTION_SLOTS];
                for (l, &a) in lanes.iter_mut().zip(&acc[s]) {
                    l[0] = a;
                }
                Self::add_features(&coef[s][N_BASIS * ACTION_SLOTS..], [feat[s]], &mut lanes);
                for (a, l) in acc[s].iter_mut().zip(lanes) {
                    *a = l[0];
                }
            }
        }
        acc
    }

    /// The minimal allowed slot and its value of each of `S` states
    /// ([`Self::values`], then the argmin over roll pair `rps[s]`'s slots).
    #[inline(always)]
    fn evaluate<const S: usize>(
        &self,
        q: &StepQ,
        nt: usize,
        blocks: [usize; S],
        rps: [RollPair; S],
        xs: [&[f64; N_CHI]; S],
        feat: [&[[f64; 3]; N_FEATURES]; S],
    ) -> [(usize, f64); S] {
        let acc = self.values(q, nt, blocks, xs, feat);
        let mut best = [(0, 0.0); S];
        for s in 0..S {
            best[s] = argmin_allowed(&acc[s], allowed_slots(&self.rolls, rps[s]));
        }
        best
    }

    /// The step whose decoupled-value tables `q` reads: `Some(q.k)` when
    /// `q` has feature terms (the tables' coverage is checked where the
    /// evaluator and its `Q`s are paired: policy load, job context).
    #[inline(always)]
    fn feature_step(&self, q: &StepQ) -> Option<usize> {
        (q.n_terms() > N_BASIS && self.decoupled.as_ref().is_some_and(|d| d.covers(q.k))).then_some(q.k)
    }

    /// Canonical form, roll pair, Q block and clamped `chi` of a state,
    /// and with `features = Some(k)` its decoupled values at step `k`.
    #[inline(always)]
    fn locate(&self, s: &State, features: Option<usize>) -> Option<Located> {
        let (c, map) = self.sym.canonicalize(s);
        let rp = c.roll_pair();
        // Canonical states always have a kept roll pair and a kept cell.
        let rpi = self.sym.roll_pair_index(rp)?;
        let cell = self.partition.cell_of(&c.chi())?;
        let mut feat = [[0.0; 3]; N_FEATURES];
        if let (Some(k), Some(d)) = (features, &self.decoupled) {
            for (j, f) in feat.iter_mut().enumerate() {
                *f = Self::feature(d, k, map, j, &c.uav[j], c.v);
            }
        }
        Some(Located {
            map,
            rp,
            block: (rpi * self.partition.n_cells()) as u32 + cell,
            x: self.partition.clamp(cell, &c.chi()),
            feat,
        })
    }

    /// The decoupled values at step `k` of canonical UAV `j` (pose `u`,
    /// target speed `v`) of a state canonicalised by `map`. Each UAV's own
    /// altitude: a relabelled state's canonical UAV j is the caller's UAV
    /// 1 - j.
    #[inline(always)]
    fn feature(d: &DecoupledValues, k: usize, map: SymmetryMap, j: usize, u: &UavRel, v: f64) -> [f64; 3] {
        let swap = matches!(map, SymmetryMap::Relabel | SymmetryMap::ReflectRelabel) as usize;
        d.lookup(k, j ^ swap, u, v)
    }

    /// Adds the feature terms (rows 36, 37 of a 38-term block) to the nine
    /// sums of each of `L` states (`acc[slot][state]`): slot `(d1, d2)`
    /// reads UAV 1's value of action `d1` and UAV 2's of `d2`. After the
    /// basis terms, in one fixed order everywhere.
    #[inline(always)]
    fn add_features<const L: usize>(
        rows: &[f64],
        feat: [&[[f64; 3]; N_FEATURES]; L],
        acc: &mut [[f64; L]; ACTION_SLOTS],
    ) {
        for (slot, a) in acc.iter_mut().enumerate() {
            for t in 0..L {
                a[t] += rows[slot] * feat[t][0][slot / 3];
                a[t] += rows[ACTION_SLOTS + slot] * feat[t][1][slot % 3];
            }
        }
    }

    /// [`Self::evaluate`] of four states in one block (roll pair `rp`),
    /// given as clamped coordinates by (coordinate, state): the same
    /// arithmetic per state, interleaved.
    #[inline(always)]
    fn evaluate4(
        &self,
        q: &StepQ,
        nt: usize,
        block: usize,
        rp: RollPair,
        xt: &[[f64; 4]; N_CHI],
        feat: [&[[f64; 3]; N_FEATURES]; 4],
    ) -> [(usize, f64); 4] {
        // Basis transposed (term, state) and sums as (slot, state): the
        // four states of a term are one 4-lane vector, the nine slots nine
        // independent accumulators.
        let mut bt = [[0.0; 4]; N_BASIS];
        quadratic_basis_lanes(xt, &mut bt);
        let block = q.block_at(block, nt);
        let mut sums = [[0.0f64; 4]; ACTION_SLOTS];
        mac4_allowed(&self.rolls, rp, &bt, block, &mut sums);
        if nt > N_BASIS {
            Self::add_features(&block[N_BASIS * ACTION_SLOTS..], feat, &mut sums);
        }
        // One block, so one roll pair and one mask for the four states.
        argmin_allowed4(&sums, [allowed_slots(&self.rolls, rp); 4])
    }

    /// Maps the canonical decision back to the state's own frame.
    #[inline(always)]
    fn finish(&self, map: SymmetryMap, rp: RollPair, (slot, v): (usize, f64)) -> (JointAction, f64) {
        match slot_action(&self.rolls, rp, slot) {
            Some(a) => (map.apply_action(a, &self.rolls), v),
            // All values NaN: hold the rolls (cannot happen for a validated
            // policy); the canonical rolls map back like any action.
            None => (map.apply_action(JointAction(rp.0), &self.rolls), f64::NAN),
        }
    }

    /// `Q(z, u)` of every allowed joint action, in the state's own frame
    /// (diagnostics: `tandem policy query --values`); empty for a state
    /// outside the policy's tables.
    pub fn action_values(&self, q: &StepQ, s: &State) -> Vec<(JointAction, f64)> {
        let Some(l) = self.locate(s, self.feature_step(q)) else {
            return Vec::new();
        };
        // The sums `evaluate` takes the minimum of, so the minimum here is
        // bit-identical to the value `decide` reports.
        let [acc] = self.values(q, q.n_terms(), [l.block as usize], [&l.x], [&l.feat]);
        (0..ACTION_SLOTS)
            .filter_map(|slot| {
                let a = slot_action(&self.rolls, l.rp, slot)?;
                Some((l.map.apply_action(a, &self.rolls), acc[slot]))
            })
            .collect()
    }

    /// `argmin_u Q(z, u)` for a state, with its minimal value. Ties go to
    /// the lowest slot, so decisions are deterministic.
    #[inline(always)]
    pub fn decide(&self, q: &StepQ, s: &State) -> (JointAction, f64) {
        match self.locate(s, self.feature_step(q)) {
            Some(l) => {
                let [best] = self.evaluate(q, q.n_terms(), [l.block as usize], [l.rp], [&l.x], [&l.feat]);
                self.finish(l.map, l.rp, best)
            }
            None => (JointAction([s.uav[0].roll, s.uav[1].roll]), f64::NAN),
        }
    }
}

/// Asks for `s` in L1 ahead of its use (a hint: no effect on results).
#[inline(always)]
fn prefetch(s: &[f64]) {
    #[cfg(target_arch = "x86_64")]
    for line in s.chunks(8) {
        // SAFETY: a prefetch only hints the cache; it never faults or
        // changes memory, and SSE is part of every x86_64 CPU.
        unsafe {
            std::arch::x86_64::_mm_prefetch::<{ std::arch::x86_64::_MM_HINT_T0 }>(line.as_ptr().cast());
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    let _ = s;
}

/// Reused buffers of [`QEvaluator::decide_all`], one set per thread.
#[derive(Default)]
struct DecideScratch {
    /// Canonical `chi` (not clamped): rows, so that a four-state group
    /// gathers four rows (columns were 28 scattered loads, from L2 at the
    /// paper's 10,000 states a task).
    chi: Vec<[f64; N_CHI]>,
    maps: Vec<SymmetryMap>,
    rps: Vec<RollPair>,
    /// Kept roll pair index, or [`NO_CELL`].
    rpi: Vec<u32>,
    cells: Vec<u32>,
    /// Decoupled values (only for a `Q` with feature terms).
    feat: Vec<[[f64; 3]; N_FEATURES]>,
    keys: Vec<u32>,
    /// Per block, zero outside `decide_all` (see there).
    count: Vec<u32>,
    /// The blocks of the batch, and where each one's run in `order` ends.
    touched: Vec<u32>,
    ends: Vec<u32>,
    order: Vec<u32>,
    /// The states left over from four-state groups, with their clamped points.
    left: Vec<(u32, [f64; N_CHI])>,
}

thread_local! {
    static DECIDE_SCRATCH: std::cell::Cell<DecideScratch> = std::cell::Cell::new(DecideScratch::default());
}

/// A state placed in the policy's tables (see [`QEvaluator::decide`]).
#[derive(Debug, Clone, Copy)]
struct Located {
    map: SymmetryMap,
    rp: RollPair,
    /// `roll_pair_index * n_cells + cell`.
    block: u32,
    x: [f64; 7],
    /// Decoupled values of each UAV's three actions (zeros without features).
    feat: [[f64; 3]; N_FEATURES],
}

/// The receding-horizon controller: always `mu_0`.
#[derive(Debug, Clone)]
pub struct Controller {
    ev: QEvaluator,
    q0: StepQ,
}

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

    /// `Q_0` checked against the evaluator and, with features, its tables.
    fn paired(ev: QEvaluator, q0: StepQ, d: Option<Arc<DecoupledValues>>) -> Result<Self, PolicyError> {
        let nt = q0.n_terms();
        q0.check(ev.sym.roll_pairs().len(), ev.partition.n_cells(), nt)?;
        check_decoupled(d.as_ref(), nt, ev.rolls.degrees())?;
        Ok(Controller {
            ev: ev.with_decoupled(d),
            q0,
        })
    }

    pub fn rolls(&self) -> &RollSet {
        &self.ev.rolls
    }

    /// `Q_0(z, u)` of every allowed joint action (diagnostics).
    pub fn action_values(&self, s: &State) -> Vec<(JointAction, f64)> {
        self.ev.action_values(&self.q0, s)
    }

    /// The roll setpoints `(u1, u2)` for a state.
    #[inline]
    pub fn decide(&self, s: &State) -> JointAction {
        self.ev.decide(&self.q0, s).0
    }

    /// The coordinates of `s` outside the policy's domain (the hull of its
    /// cells' boxes), in the caller's frame: `decide` clamps them. Headings
    /// are not checked: they wrap, and the mesh covers the whole circle.
    pub fn out_of_domain(&self, s: &State) -> Vec<OutOfDomain> {
        self.ev.out_of_domain(s)
    }
}

/// A state coordinate outside the policy's domain (see
/// [`Controller::out_of_domain`]), in the frame of the state given.
#[derive(Debug, Clone, PartialEq)]
pub struct OutOfDomain {
    /// `x1`, `y1`, `x2`, `y2` or `v` (the order of `x1,y1,psi1,r1,x2,y2,psi2,r2,v`).
    pub field: &'static str,
    pub value: f64,
    /// The domain along this coordinate.
    pub lo: f64,
    pub hi: f64,
    /// What the policy evaluates instead (the clamp into the state's cell).
    pub clamped: f64,
}

impl QEvaluator {
    fn out_of_domain(&self, s: &State) -> Vec<OutOfDomain> {
        use crate::regress::symmetry::SymmetryMap;
        let Some(l) = self.locate(s, None) else {
            return Vec::new();
        };
        let (reflect, relabel) = match l.map {
            SymmetryMap::Identity => (false, false),
            SymmetryMap::Reflect => (true, false),
            SymmetryMap::Relabel => (false, true),
            SymmetryMap::ReflectRelabel => (true, true),
        };
        let (c, _) = self.sym.canonicalize(s);
        let chi = c.chi();
        let hull = self.partition.hull();
        let names = [["x1", "y1"], ["x2", "y2"]];
        let mut out = Vec::new();
        for j in [0, 1, 3, 4, 6] {
            let (v, lo, hi) = (chi[j], hull.lo[j], hull.hi[j]);
            if v >= lo && v <= hi {
                continue;
            }
            let (field, neg) = match j {
                6 => ("v", false),
                _ => {
                    // Canonical UAV i is the caller's UAV i, or the other
                    // one when relabelled; reflection negates y.
                    let i = usize::from(j >= 3) ^ usize::from(relabel);
                    let is_y = j == 1 || j == 4;
                    (names[i][usize::from(is_y)], is_y && reflect)
                }
            };
            let (value, lo, hi, clamped) = if neg {
                (-v, -hi, -lo, -l.x[j])
            } else {
                (v, lo, hi, l.x[j])
            };
            out.push(OutOfDomain {
                field,
                value,
                lo,
                hi,
                clamped,
            });
        }
        // The caller's field order, whatever the relabelling did.
        let order = ["x1", "y1", "x2", "y2", "v"];
        out.sort_by_key(|o| order.iter().position(|&f| f == o.field));
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::num::rng::{Purpose, Stream};
    use crate::regress::mesh::test_support::cfg;
    use crate::strategy::closed_loop::initial_condition;

    #[test]
    fn preset_config_hashes_are_pinned() {
        // Every digest covers the config's TOML: a preset's bytes must not
        // change (a config without roll_library.file is stored as written).
        for (name, want) in [
            (
                "paper",
                "ff1cdead4fadff726cac601d9416b016fb2d83cb654fe72acd1b2537eb01eb67",
            ),
            (
                "quick",
                "adc3af38a8c9eb5ba4ce1645a89425a59fda6f5963d53df139fb96b30bdcc662",
            ),
        ] {
            let c = Config::preset(name).unwrap();
            assert_eq!(config_hash(&c.with_library_content("ab")), config_hash(&c));
            assert_eq!(config_hash(&c), want, "{name}");
        }
    }

    fn setup(mode: crate::model::config::Symmetry) -> (Config, QEvaluator, StepQ) {
        setup_with([2, 2, 2, 2, 2, 2, 1], mode, 3)
    }

    /// An evaluator over `cells` and a `Q` of uniform [-1, 1] coefficients.
    fn setup_with(
        cells: [usize; 7],
        mode: crate::model::config::Symmetry,
        seed: u64,
    ) -> (Config, QEvaluator, StepQ) {
        let c = cfg(cells, 100, mode);
        let (_, part) = Partition::build(&c).unwrap();
        let ev = QEvaluator::with_partition(&c, part);
        let mut q = StepQ::zeros(0, ev.sym.roll_pairs().len(), ev.partition.n_cells());
        let mut rng = Stream::new(seed, Purpose::Test, &[]);
        for x in q.coef.iter_mut() {
            *x = rng.uniform_in(-1.0, 1.0);
        }
        (c, ev, q)
    }

    #[test]
    fn dispatched_and_portable_decisions_agree() {
        let (c, ev, q) = setup(crate::model::config::Symmetry::Paper);
        let mut rng = Stream::new(4, Purpose::Test, &[]);
        let mut batch = StateBatch::with_capacity(3000);
        for _ in 0..3000 {
            let mut s = initial_condition(&c, &ev.rolls, &mut rng);
            s.uav[0].roll = rng.below(5) as u8;
            s.uav[1].roll = rng.below(5) as u8;
            batch.push(&s);
        }
        let mut a = vec![JointAction([0, 0]); 3000];
        let mut b = a.clone();
        ev.decide_all(&q, &batch, &mut a);
        ev.decide_all_portable(&q, &batch, &mut b);
        assert_eq!(a, b);
        // Grouping by block changes nothing: one state at a time agrees.
        let one: Vec<JointAction> = (0..3000).map(|i| ev.decide(&q, &batch.get(i)).0).collect();
        assert_eq!(a, one);
        // And every decision is an allowed action from the state's rolls.
        for (i, act) in a.iter().enumerate() {
            let s = batch.get(i);
            assert!(
                ev.rolls.is_allowed(s.uav[0].roll, act.0[0]) && ev.rolls.is_allowed(s.uav[1].roll, act.0[1])
            );
        }
    }

    /// The per-thread scratch (block counters kept at zero between calls,
    /// sized by the largest table seen) carries nothing from one batch to
    /// the next: batches of several sizes, with states outside the tables
    /// (a roll off the set, NaN and far positions), alternate between two
    /// evaluators of different table sizes, and every decision is the
    /// one-state decision.
    #[test]
    fn batches_in_sequence_decide_as_single_states() {
        let big = setup(crate::model::config::Symmetry::Paper);
        let small = setup_with([1, 1, 2, 1, 1, 2, 1], crate::model::config::Symmetry::None, 5);
        let mut rng = Stream::new(6, Purpose::Test, &[]);
        for (round, n) in [3000usize, 1, 0, 17, 500, 2, 3000, 5].into_iter().enumerate() {
            let (c, ev, q) = if round % 2 == 0 { &big } else { &small };
            let mut batch = StateBatch::with_capacity(n);
            for i in 0..n {
                let mut s = initial_condition(c, &ev.rolls, &mut rng);
                s.uav[0].roll = rng.below(5) as u8;
                s.uav[1].roll = rng.below(5) as u8;
                match i % 23 {
                    3 => s.uav[1].roll = 9,
                    7 => s.uav[0].x = f64::NAN,
                    11 => s.uav[1].y = 1e6,
                    _ => {}
                }
                batch.push(&s);
            }
            let mut a = vec![JointAction([0, 0]); n];
            ev.decide_all(q, &batch, &mut a);
            for (i, act) in a.iter().enumerate() {
                assert_eq!(*act, ev.decide(q, &batch.get(i)).0, "round {round}, state {i}");
            }
        }
    }

    #[test]
    fn allowed_slot_mask_matches_slot_action() {
        for n in 1..=7usize {
            let rolls = RollSet::new(&(0..n).map(|i| i as f64 * 10.0).collect::<Vec<_>>());
            for r1 in 0..n as u8 {
                for r2 in 0..n as u8 {
                    let rp = RollPair([r1, r2]);
                    let m = allowed_slots(&rolls, rp);
                    for slot in 0..ACTION_SLOTS {
                        assert_eq!(
                            m >> slot & 1 == 1,
                            slot_action(&rolls, rp, slot).is_some(),
                            "{n} {rp:?} {slot}"
                        );
                    }
                    assert_eq!(m >> ACTION_SLOTS, 0);
                }
            }
        }
    }

    /// A value drawn from a mix of ordinary numbers and the edge cases the
    /// selects must order like the scalar comparisons: +-0, +-inf, NaN,
    /// and ties (a few repeated values).
    fn edgy(rng: &mut Stream) -> f64 {
        match rng.below(10) {
            0 => [0.0, -0.0, f64::INFINITY, f64::NEG_INFINITY, f64::NAN][rng.below(5)],
            1..=3 => [1.5, -2.25, 7.0][rng.below(3)],
            _ => rng.uniform_in(-10.0, 10.0),
        }
    }

    #[test]
    fn four_lane_argmin_is_the_scalar_argmin_bit_for_bit() {
        let mut rng = Stream::new(6, Purpose::Test, &[]);
        for _ in 0..20_000 {
            let sums: [[f64; 4]; ACTION_SLOTS] =
                std::array::from_fn(|_| std::array::from_fn(|_| edgy(&mut rng)));
            // Any mask, including none allowed and all allowed.
            let allowed: [u16; 4] = std::array::from_fn(|_| rng.below(1 << ACTION_SLOTS) as u16);
            let four = argmin_allowed4(&sums, allowed);
            for t in 0..4 {
                let lane: [f64; ACTION_SLOTS] = std::array::from_fn(|slot| sums[slot][t]);
                let (slot, v) = argmin_allowed(&lane, allowed[t]);
                assert_eq!(four[t].0, slot, "lane {t} of {sums:?} mask {:b}", allowed[t]);
                assert_eq!(four[t].1.to_bits(), v.to_bits(), "lane {t} of {sums:?}");
            }
        }
    }

    /// The four-state evaluation (grouped states of one block) and the
    /// two-state one of leftovers (any blocks) give each state the slot and
    /// value bits of evaluating it alone, with and without the two
    /// decoupled-feature terms, and with states repeated within a group.
    #[test]
    fn four_state_evaluation_is_one_state_evaluation_bit_for_bit() {
        let (_, ev, q36) = setup(crate::model::config::Symmetry::Paper);
        let mut rng = Stream::new(7, Purpose::Test, &[]);
        let (nrp, nc) = (q36.n_roll_pairs, q36.n_cells);
        let mut q38 = StepQ::zeros_with(0, nrp, nc, N_BASIS + 2);
        for x in q38.coef.iter_mut() {
            *x = rng.uniform_in(-1.0, 1.0);
        }
        for (q, nt) in [(&q36, N_BASIS), (&q38, N_BASIS + 2)] {
            assert_eq!(q.n_terms(), nt);
            for _ in 0..2_000 {
                let block = rng.below(nrp * nc) as u32;
                let rpi = block as usize / nc;
                let mut located = || Located {
                    map: crate::regress::symmetry::SymmetryMap::Identity,
                    rp: ev.sym.roll_pairs()[rpi],
                    block,
                    x: std::array::from_fn(|_| edgy(&mut rng)),
                    feat: std::array::from_fn(|_| std::array::from_fn(|_| rng.uniform_in(-5.0, 5.0))),
                };
                let mut ls: Vec<Located> = (0..4).map(|_| located()).collect();
                if rng.below(4) == 0 {
                    ls[3] = ls[1];
                }
                let xt = std::array::from_fn(|j| std::array::from_fn(|t| ls[t].x[j]));
                let feat = std::array::from_fn(|t| &ls[t].feat);
                let four = ev.evaluate4(q, nt, block as usize, ls[0].rp, &xt, feat);
                // Leftover pairs: the first state with one of another block.
                let other = rng.below(nrp * nc);
                let other_rp = ev.sym.roll_pairs()[other / nc];
                let two = ev.evaluate(
                    q,
                    nt,
                    [block as usize, other],
                    [ls[0].rp, other_rp],
                    [&ls[0].x, &ls[1].x],
                    [&ls[0].feat, &ls[1].feat],
                );
                let one = |block: usize, rp: RollPair, l: &Located| {
                    ev.evaluate(q, nt, [block], [rp], [&l.x], [&l.feat])[0]
                };
                let alone = one(other, other_rp, &ls[1]);
                assert_eq!(
                    (two[1].0, two[1].1.to_bits()),
                    (alone.0, alone.1.to_bits()),
                    "{nt} terms"
                );
                for t in 0..4 {
                    let (slot, v) = one(block as usize, ls[t].rp, &ls[t]);
                    assert_eq!(four[t].0, slot, "state {t}, {nt} terms");
                    assert_eq!(four[t].1.to_bits(), v.to_bits(), "state {t}, {nt} terms");
                    if t == 0 {
                        assert_eq!((two[0].0, two[0].1.to_bits()), (slot, v.to_bits()), "{nt} terms");
                    }
                }
            }
        }
    }

    /// The spans `evaluate4` sums over are the argmin's allowed slots, for
    /// every roll pair of sets of one to seven rolls.
    #[test]
    fn allowed_spans_are_the_allowed_slots() {
        for n in 1..=7usize {
            let deg: Vec<f64> = (0..n).map(|i| 15.0 * i as f64 - 45.0).collect();
            let rolls = RollSet::new(&deg);
            for r1 in 0..n as RollIndex {
                for r2 in 0..n as RollIndex {
                    let ((a1, n1), (a2, n2)) = (allowed_span(&rolls, r1), allowed_span(&rolls, r2));
                    let mut m = 0u16;
                    for d1 in a1..a1 + n1 {
                        for d2 in a2..a2 + n2 {
                            m |= 1 << (d1 * 3 + d2);
                        }
                    }
                    assert_eq!(
                        m,
                        allowed_slots(&rolls, RollPair([r1, r2])),
                        "n {n}, rolls ({r1}, {r2})"
                    );
                }
            }
        }
    }

    #[test]
    fn argmin_matches_brute_force_and_slots_roundtrip() {
        let (c, ev, q) = setup(crate::model::config::Symmetry::None);
        let mut rng = Stream::new(5, Purpose::Test, &[]);
        for _ in 0..500 {
            let mut s = initial_condition(&c, &ev.rolls, &mut rng);
            s.uav[0].roll = rng.below(5) as u8;
            s.uav[1].roll = rng.below(5) as u8;
            let (a, v) = ev.decide(&q, &s);
            let rp = s.roll_pair();
            let rpi = ev.sym.roll_pair_index(rp).unwrap();
            let cell = ev.partition.cell_of(&s.chi()).unwrap();
            let x = ev.partition.clamp(cell, &s.chi());
            let best = JointAction::allowed(&ev.rolls, rp)
                .into_iter()
                .map(|u| {
                    let slot = action_slot(rp, u);
                    assert_eq!(slot_action(&ev.rolls, rp, slot), Some(u));
                    (
                        u,
                        crate::regress::basis::eval_quadratic(&q.get(rpi, cell as usize, slot), &x),
                    )
                })
                .fold(
                    (a, f64::INFINITY),
                    |b, (u, val)| if val < b.1 { (u, val) } else { b },
                );
            assert_eq!(a, best.0);
            assert!((v - best.1).abs() <= 1e-9 * v.abs().max(1.0));
        }
    }

    #[test]
    fn out_of_domain_names_the_callers_fields_in_every_symmetry_mode() {
        use crate::model::config::Symmetry;
        for mode in [Symmetry::None, Symmetry::Exact, Symmetry::Paper] {
            let (c, ev, q) = setup(mode);
            let ctl = Controller { ev, q0: q };
            let mut rng = Stream::new(6, Purpose::Test, &[]);
            for _ in 0..200 {
                let mut s = initial_condition(&c, &ctl.ev.rolls, &mut rng);
                s.uav[0].x = 1e300;
                s.uav[1].y = -1e6 * s.uav[1].y.signum();
                s.v = 100.0;
                let o = ctl.out_of_domain(&s);
                let fields: Vec<_> = o.iter().map(|o| o.field).collect();
                assert_eq!(fields, ["x1", "y2", "v"], "{mode:?} {s:?} {o:?}");
                assert_eq!((o[0].value, o[1].value, o[2].value), (1e300, s.uav[1].y, 100.0));
                for d in &o {
                    assert!(d.lo <= d.hi && d.clamped >= d.lo && d.clamped <= d.hi, "{d:?}");
                    assert!(d.value < d.lo || d.value > d.hi, "{d:?}");
                }
            }
        }
    }

    #[test]
    fn corrupted_policy_bytes_are_rejected() {
        assert!(matches!(
            PolicyData::from_bytes(b"nonsense"),
            Err(PolicyError::Magic)
        ));
        let mut bytes = MAGIC_FULL.to_vec();
        bytes.extend_from_slice(&99u32.to_le_bytes());
        assert!(matches!(
            PolicyData::from_bytes(&bytes),
            Err(PolicyError::Schema { found: 99 })
        ));
        bytes.truncate(8);
        bytes.extend_from_slice(&LEGACY_SCHEMA.to_le_bytes());
        bytes.extend_from_slice(&[1, 2, 3]);
        assert!(matches!(
            PolicyData::from_bytes(&bytes),
            Err(PolicyError::Decode(_))
        ));
        bytes.truncate(8);
        bytes.extend_from_slice(&POLICY_SCHEMA.to_le_bytes());
        bytes.extend_from_slice(&[1, 2, 3]);
        assert!(matches!(
            PolicyData::from_bytes(&bytes),
            Err(PolicyError::Decode(_))
        ));
    }

    fn deployed() -> DeployedPolicy {
        let (cfg, ev, q) = setup(crate::model::config::Symmetry::Paper);
        DeployedPolicy {
            provenance: Provenance {
                config_hash: config_hash(&cfg),
                roll_library_hash: "r".into(),
                seed: cfg.seed,
                crate_version: "t".into(),
            },
            policy_digest: "d".into(),
            roll_set_deg: cfg.uav.roll_set_deg.clone(),
            symmetry: cfg.regression.symmetry,
            partition: ev.partition.spec(),
            q0: q,
            decoupled: None,
        }
    }

    #[test]
    fn bit_flips_anywhere_in_a_deployed_policy_are_refused() {
        // Schema 2 files had no checksum: 30 of 30 flips in the Q region
        // loaded and changed decisions. Every bit of the file is covered
        // now (header flips fail the magic or schema check, the rest the
        // checksum). The file is 1.5 MB, so: every bit of the first and
        // last 64 bytes (header, trailer) and 1,500 bits spread over the
        // rest, each a full load.
        let bytes = deployed().to_bytes().unwrap();
        assert!(DeployedPolicy::from_bytes(&bytes).is_ok());
        let n = bytes.len() * 8;
        let bits = (0..512)
            .chain(n - 512..n)
            .chain((512..n - 512).step_by((n - 1024) / 1500 + 1));
        for bit in bits {
            let mut b = bytes.clone();
            b[bit / 8] ^= 1 << (bit % 8);
            assert!(
                DeployedPolicy::from_bytes(&b).is_err(),
                "bit {bit} flipped and accepted"
            );
        }
        // Truncation and appended bytes too.
        assert!(DeployedPolicy::from_bytes(&bytes[..bytes.len() - 1]).is_err());
        let mut longer = bytes.clone();
        longer.push(0);
        assert!(matches!(
            DeployedPolicy::from_bytes(&longer),
            Err(PolicyError::Checksum)
        ));
    }

    #[test]
    fn legacy_schema_2_files_still_load() {
        // What schema 2 wrote: header and body, no trailer.
        let d = deployed();
        let mut old = MAGIC_DEPLOY.to_vec();
        old.extend_from_slice(&LEGACY_SCHEMA.to_le_bytes());
        old.extend_from_slice(&postcard::to_allocvec(&d).unwrap());
        let back = DeployedPolicy::from_bytes(&old).unwrap();
        assert_eq!(back.q0, d.q0);
    }
}
