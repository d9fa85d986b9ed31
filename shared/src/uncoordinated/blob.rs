//! The distributed job's blobs (checkpoints, committed steps, value
//! tables) and the checks every worker result and stored table passes.

use super::context::*;
use crate::model::roll::RollIndex;
use crate::store::codec::{self, CodecError, Schema};
use serde::{Deserialize, Serialize};

// --- The distributed job's blobs (coordinator checkpoints, committed steps).

pub(super) const MAGIC_TABLE: &[u8; 8] = b"TANDEMV\x01";
pub(super) const MAGIC_CHUNKS: &[u8; 8] = b"TANDEMC\x01";
pub(super) const MAGIC_STEP_TABLES: &[u8; 8] = b"TANDEMI\x01";

/// The uncoordinated formats' one schema (no checksum trailer: their blobs
/// are verified by content address in the store).
pub(super) const SCHEMA: Schema = Schema {
    number: UNCOORDINATED_SCHEMA,
    checksummed: false,
};

impl From<CodecError> for UncoordinatedError {
    fn from(e: CodecError) -> Self {
        match e {
            CodecError::Magic => UncoordinatedError::Magic,
            CodecError::Schema { found } => UncoordinatedError::Schema { found },
            CodecError::Checksum => UncoordinatedError::Decode("checksum mismatch".into()),
            CodecError::Decode(m) => UncoordinatedError::Decode(m),
        }
    }
}

pub(super) fn encode_blob<T: Serialize>(magic: &[u8; 8], v: &T) -> Result<Vec<u8>, UncoordinatedError> {
    Ok(codec::encode(magic, SCHEMA, v)?)
}

pub(super) fn decode_blob<T: for<'de> Deserialize<'de>>(
    magic: &[u8; 8],
    bytes: &[u8],
) -> Result<T, UncoordinatedError> {
    Ok(codec::decode(magic, &[SCHEMA], bytes)?)
}

/// Finished tasks of one step, as checkpointed by the coordinator.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ChunkBatch {
    pub k: usize,
    pub results: Vec<ChunkResult>,
}

impl ChunkBatch {
    pub fn to_bytes(&self) -> Result<Vec<u8>, UncoordinatedError> {
        encode_blob(MAGIC_CHUNKS, self)
    }

    /// Decodes only; every result still needs `check_result`.
    pub fn from_bytes(bytes: &[u8]) -> Result<Self, UncoordinatedError> {
        decode_blob(MAGIC_CHUNKS, bytes)
    }
}

/// A committed step `k` of an uncoordinated job: the content hashes of the
/// `V_k` / `pi_k` table blob of each altitude. Small, so the manifest names
/// it and a worker fetches only the (large) table it needs.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StepTables {
    pub k: usize,
    /// Indexed like `config.uav.altitudes`.
    pub tables: [String; 2],
}

impl StepTables {
    pub fn to_bytes(&self) -> Result<Vec<u8>, UncoordinatedError> {
        encode_blob(MAGIC_STEP_TABLES, self)
    }

    /// Decodes and checks it is step `k`'s index naming two sha256 blobs.
    pub fn from_bytes(bytes: &[u8], k: usize) -> Result<Self, UncoordinatedError> {
        let s: StepTables = decode_blob(MAGIC_STEP_TABLES, bytes)?;
        if s.k != k {
            return Err(UncoordinatedError::Table(format!(
                "step index holds step {}, expected step {k}",
                s.k
            )));
        }
        for t in &s.tables {
            if t.len() != 64 || !t.chars().all(|c| c.is_ascii_hexdigit()) {
                return Err(UncoordinatedError::Table(format!(
                    "step {k} index: `{t}` is not a sha256 blob name"
                )));
            }
        }
        Ok(s)
    }
}

impl ValueTable {
    pub fn to_bytes(&self) -> Result<Vec<u8>, UncoordinatedError> {
        encode_blob(MAGIC_TABLE, self)
    }
}

impl UncoordinatedContext {
    /// Decodes a committed `V_k` table of `altitude` and checks it against
    /// the grid (sizes, finite values, allowed actions): workers and the
    /// coordinator read these from the store.
    pub fn decode_table(
        &self,
        bytes: &[u8],
        altitude: usize,
        k: usize,
    ) -> Result<ValueTable, UncoordinatedError> {
        let t: ValueTable = decode_blob(MAGIC_TABLE, bytes)?;
        let bad = |m: String| Err(UncoordinatedError::Table(m));
        if t.altitude != altitude || t.k != k {
            return bad(format!(
                "holds V_{} at altitude index {}, expected V_{k} at altitude index {altitude}",
                t.k, t.altitude
            ));
        }
        let n = self.grid.n_states();
        if t.values.len() != n || t.actions.len() != n {
            return bad(format!(
                "V_{k}: {} values and {} actions for {n} grid states",
                t.values.len(),
                t.actions.len()
            ));
        }
        if let Some(i) = t.values.iter().position(|v| !v.is_finite()) {
            return bad(format!("V_{k}: value of state {i} is not finite"));
        }
        let plane = self.grid.plane();
        for (i, &u) in t.actions.iter().enumerate() {
            let ir = self.grid.block_coords(i / plane).2 as RollIndex;
            if !self.rolls.is_allowed(ir, u) {
                return bad(format!(
                    "pi_{k}: action {u} of state {i} is not allowed from roll {ir}"
                ));
            }
        }
        Ok(t)
    }

    /// States of a chunk (its result holds this many values and actions).
    pub fn chunk_len(&self, chunk: u32) -> usize {
        let (lo, hi) = self.chunk_range(chunk);
        hi.saturating_sub(lo) as usize
    }

    /// Largest chunk result in bytes (values f32 + actions u8 per state):
    /// what bounds the size of a submission.
    pub fn max_chunk_bytes(&self) -> usize {
        self.chunk_states.min(self.computed) as usize * 5
    }

    /// Whether a result (from a worker or a checkpoint) is acceptable for
    /// step `k`: a task of the step, one value and one action per state of
    /// the chunk, finite values, every action allowed from its state's roll.
    pub fn check_result(&self, r: &ChunkResult, k: usize) -> Result<(), UncoordinatedError> {
        let task = r.task;
        let bad = |msg: String| Err(UncoordinatedError::Task { task, msg });
        if task.k != k {
            return bad(format!("is not a task of step {k}"));
        }
        self.check_task(task)?;
        let n = self.chunk_len(task.chunk);
        if r.values.len() != n || r.actions.len() != n {
            return bad(format!(
                "{} values and {} actions for {n} states",
                r.values.len(),
                r.actions.len()
            ));
        }
        if let Some(i) = r.values.iter().position(|v| !v.is_finite()) {
            return bad(format!("value {i} is not finite"));
        }
        let (lo, hi) = self.chunk_range(task.chunk);
        let mut off = 0;
        for (b, p0, p1) in self.pieces(lo, hi) {
            let ir = self.grid.block_coords(b).2 as RollIndex;
            for (i, &u) in r.actions[off..off + p1 - p0].iter().enumerate() {
                if !self.rolls.is_allowed(ir, u) {
                    return bad(format!(
                        "action {u} of state {} is not allowed from roll {ir}",
                        off + i
                    ));
                }
            }
            off += p1 - p0;
        }
        Ok(())
    }
}
