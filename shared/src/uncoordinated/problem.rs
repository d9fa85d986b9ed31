//! The uncoordinated baseline as a backward-step problem (the distributed
//! job's shape, `crate::job::problem`): a task is a grid chunk of one altitude,
//! step `k`'s tasks are both altitudes' chunks (one lease phase for both),
//! a committed step is one `V_k` / `pi_k` table blob per altitude plus the
//! small index naming them, and the policy is built from `V_0` / `pi_0`
//! exactly as `solve` builds it.

use super::{blob::*, context::*, policy::*, solve::*};
use crate::job::problem::{part_names, BackwardProblem, CommittedStep};
use crate::regress::lasso::LassoWorkspace;
use crate::store::JobKind;
use std::collections::BTreeMap;
use std::collections::HashMap;
use std::sync::Arc;

/// `V_{k+1}` by altitude index: what a step's chunks read.
pub type NextTables = HashMap<usize, Arc<ValueTable>>;

/// A committed uncoordinated step: its index of table blobs, and `V_0`
/// itself once step 0 is committed or read back (the policy needs it).
pub struct UncoordinatedStep {
    pub index: StepTables,
    pub v0: Option<[ValueTable; 2]>,
}

impl BackwardProblem for UncoordinatedContext {
    type Task = UncoordinatedTask;
    type Record = ChunkResult;
    type Result = Arc<ChunkResult>;
    type Later = NextTables;
    type Step = UncoordinatedStep;
    type Error = UncoordinatedError;
    const KIND: JobKind = JobKind::Uncoordinated;

    fn horizon(&self) -> usize {
        self.horizon
    }

    fn step_tasks(&self, k: usize) -> Vec<UncoordinatedTask> {
        self.tasks(0, k).into_iter().chain(self.tasks(1, k)).collect()
    }

    fn step_work(&self, _: usize) -> (u64, u64) {
        (2 * self.lookups_per_step(), 2 * self.n_chunks() as u64)
    }

    fn run_task(
        &self,
        _: &mut LassoWorkspace,
        later: &NextTables,
        task: UncoordinatedTask,
    ) -> Result<ChunkResult, UncoordinatedError> {
        match later.get(&task.altitude) {
            Some(v) => run_chunk(self, task, v),
            None => Err(UncoordinatedError::Task {
                task,
                msg: format!(
                    "the lease names no V_{} table for altitude index {}",
                    task.k + 1,
                    task.altitude
                ),
            }),
        }
    }

    fn malform(record: &mut ChunkResult) {
        record.values.pop();
    }

    fn check(
        &self,
        k: usize,
        record: ChunkResult,
    ) -> Result<(UncoordinatedTask, Arc<ChunkResult>), UncoordinatedError> {
        self.check_result(&record, k)?;
        Ok((record.task, Arc::new(record)))
    }

    fn encode_checkpoint(
        k: usize,
        results: Vec<(UncoordinatedTask, Arc<ChunkResult>)>,
    ) -> Result<Vec<u8>, UncoordinatedError> {
        ChunkBatch {
            k,
            results: results
                .into_iter()
                .map(|(_, r)| Arc::unwrap_or_clone(r))
                .collect(),
        }
        .to_bytes()
    }

    fn decode_checkpoint(
        &self,
        bytes: &[u8],
        k: usize,
    ) -> Result<Vec<(UncoordinatedTask, Arc<ChunkResult>)>, UncoordinatedError> {
        let batch = ChunkBatch::from_bytes(bytes)?;
        if batch.k != k {
            return Err(UncoordinatedError::Table(format!(
                "it is for step {}, not {k}",
                batch.k
            )));
        }
        batch.results.into_iter().map(|r| self.check(k, r)).collect()
    }

    fn commit_step(
        &self,
        k: usize,
        results: BTreeMap<UncoordinatedTask, Arc<ChunkResult>>,
    ) -> Result<CommittedStep<UncoordinatedStep>, UncoordinatedError> {
        let mut per: [Vec<ChunkResult>; 2] = [Vec::new(), Vec::new()];
        for (t, r) in results {
            // Checked on arrival: the altitude index is 0 or 1.
            per[t.altitude.min(1)].push(Arc::unwrap_or_clone(r));
        }
        let [a, b] = per;
        let tables = [assemble(self, 0, k, a)?, assemble(self, 1, k, b)?];
        let parts = vec![tables[0].to_bytes()?, tables[1].to_bytes()?];
        let [t0, t1]: [String; 2] = part_names(&parts)
            .try_into()
            .map_err(|_| UncoordinatedError::Table("internal: two table blobs expected".into()))?;
        let index = StepTables { k, tables: [t0, t1] };
        let blob = index.to_bytes()?;
        let v0 = (k == 0).then_some(tables);
        Ok(CommittedStep {
            step: UncoordinatedStep { index, v0 },
            blob,
            parts,
        })
    }

    fn decode_step(&self, k: usize, bytes: &[u8]) -> Result<UncoordinatedStep, UncoordinatedError> {
        Ok(UncoordinatedStep {
            index: StepTables::from_bytes(bytes, k)?,
            v0: None,
        })
    }

    fn step_parts(step: &UncoordinatedStep) -> Vec<String> {
        step.index.tables.to_vec()
    }

    /// `V_0` is decoded (checked against the grid) and kept for the
    /// policy; a later step's tables need only be present and intact.
    fn with_parts(
        &self,
        k: usize,
        mut step: UncoordinatedStep,
        parts: Vec<Vec<u8>>,
    ) -> Result<UncoordinatedStep, UncoordinatedError> {
        if k == 0 {
            let mut v0 = Vec::with_capacity(2);
            for (a, bytes) in parts.iter().enumerate() {
                v0.push(self.decode_table(bytes, a, 0).map_err(|e| {
                    UncoordinatedError::Table(format!("V_0 table blob {}: {e}", step.index.tables[a.min(1)]))
                })?);
            }
            step.v0 = Some(
                v0.try_into()
                    .map_err(|_| UncoordinatedError::Table("internal: two V_0 tables expected".into()))?,
            );
        }
        Ok(step)
    }

    fn policy(
        &self,
        mut steps: BTreeMap<usize, UncoordinatedStep>,
    ) -> Result<(String, Vec<u8>), UncoordinatedError> {
        let tables = steps
            .remove(&0)
            .and_then(|s| s.v0)
            .ok_or_else(|| UncoordinatedError::Table("internal: the policy without V_0".into()))?;
        let alts = tables.map(|t| AltitudePolicy {
            altitude_m: self.config.uav.altitudes[t.altitude],
            actions: t.actions,
            values: t.values,
        });
        let policy = UncoordinatedPolicy::new(self, alts);
        Ok((policy.digest(), policy.to_bytes()?))
    }
}
