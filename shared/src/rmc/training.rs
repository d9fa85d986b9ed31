//! The backward pass of regression Monte Carlo (SPEC 6, Algorithm 3).
//!
//! The unit of work is a task `(k, roll pair, action, cell)`: simulate one
//! pathwise cost from every mesh point of the cell (with the roll pair
//! appended) under the action at step k and the fitted `mu_{k+1..K-1}`
//! after, then fit the cell's square-root lasso. [`run_task`] is a pure
//! function of the job inputs, the task key and the later `Q`s: the same
//! bits on any machine, thread count or retry. The coordinator of the
//! distributed job farms exactly this function out.

use crate::decoupled::{DecoupledValues, N_FEATURES};
use crate::job::problem::{BackwardProblem, CommittedStep};
use crate::model::config::Config;
use crate::model::gec::CostKind;
use crate::model::kernel::{StateBatch, TransitionKernel};
use crate::model::roll::{RollLibrary, RollLibraryError};
use crate::model::state::{JointAction, RollPair, State, UavRel};
use crate::num::rng::{Purpose, Stream, StreamKey};
use crate::regress::basis::N_BASIS;
use crate::regress::lasso::{
    fit_cell_with_design, fit_cell_with_features, CellDesign, CellFit, FitDiagnostics, FitError,
    LassoWorkspace,
};
use crate::regress::mesh::{combo_index, Mesh};
use crate::regress::partition::Partition;
use crate::rmc::policy::{
    slot_action, PolicyData, Provenance, QEvaluator, StepBlob, StepFitSummary, StepQ, ACTION_SLOTS,
};
use crate::store::JobKind;
use rayon::prelude::*;
use std::collections::BTreeMap;
use std::sync::Arc;

/// Identity of one task; also the key of its random streams. The derived
/// order is the canonical task order of [`TrainingContext::tasks`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, serde::Serialize, serde::Deserialize)]
pub struct TaskKey {
    pub k: usize,
    /// Index into the kept roll pairs (`Symmetries::roll_pairs`).
    pub roll_pair: usize,
    /// Action slot (see [`crate::rmc::policy::action_slot`]).
    pub slot: usize,
    pub cell: u32,
}

#[derive(Debug, thiserror::Error)]
pub enum TrainingError {
    #[error(transparent)]
    RollLibrary(#[from] RollLibraryError),
    #[error("mesh: {0}")]
    Mesh(String),
    #[error("task {key:?}: {source}")]
    Fit {
        key: TaskKey,
        #[source]
        source: FitError,
    },
    #[error("transition kernel: {0}")]
    Kernel(#[from] crate::model::kernel::KernelError),
    #[error("task {0:?} is not part of this job")]
    BadTask(TaskKey),
    #[error("later policy steps are missing or misnumbered for step {0}")]
    MissingSteps(usize),
    #[error("regression.decoupled_values: {0}")]
    Decoupled(String),
    #[error("iteration.base: {0}")]
    Base(String),
    #[error(transparent)]
    Record(#[from] FitRecordError),
    #[error(transparent)]
    Blob(#[from] crate::rmc::policy::PolicyError),
    #[error("it is for step {found}, not {k}")]
    WrongStep { found: usize, k: usize },
}

/// Everything a task needs, derived deterministically from (config, roll
/// library): built once per job (or per worker) and shared read-only.
pub struct TrainingContext {
    pub config: Config,
    pub roll_library_hash: String,
    pub kernel: TransitionKernel,
    pub mesh: Mesh,
    /// Built from the mesh, which it reorders so each cell is contiguous.
    pub layout: Partition,
    pub eval: QEvaluator,
    /// Per cell, what its fits share whatever the response (basis means and
    /// Gram block): computed once here instead of in each of the cell's
    /// `K x combinations` fits.
    designs: Vec<CellDesign>,
    /// `g_b` of each mesh point (mesh order): a state's stage cost depends
    /// on the positions alone, so every task of a cell starts from the same
    /// costs, whatever its step, roll pair or action.
    point_cost: Vec<f64>,
    /// SPEC 6.1 feature tables of every step, when the config names them.
    pub decoupled: Option<Arc<DecoupledValues>>,
    /// SPEC 7.2: the base policy's tables (`iteration.base`), which the
    /// paths follow after the task's action.
    pub base: Option<Arc<DecoupledValues>>,
}

impl TrainingContext {
    /// The context of a job without decoupled-value features.
    pub fn new(config: &Config, lib: &RollLibrary) -> Result<Self, TrainingError> {
        Self::with_decoupled(config, lib, None)
    }

    /// The context with the feature tables the config's
    /// `regression.decoupled_values` names (required then, refused otherwise).
    pub fn with_decoupled(
        config: &Config,
        lib: &RollLibrary,
        decoupled: Option<Arc<DecoupledValues>>,
    ) -> Result<Self, TrainingError> {
        Self::with_inputs(config, lib, decoupled, None)
    }

    /// The context with every table the config names: the features of
    /// `regression.decoupled_values` and the base of `iteration.base`
    /// (each required then, refused otherwise).
    pub fn with_inputs(
        config: &Config,
        lib: &RollLibrary,
        decoupled: Option<Arc<DecoupledValues>>,
        base: Option<Arc<DecoupledValues>>,
    ) -> Result<Self, TrainingError> {
        match (&config.iteration, &base) {
            (None, None) => {}
            (Some(it), None) => {
                return Err(TrainingError::Base(format!(
                    "`{}` names the base policy's tables, but none were given",
                    it.base
                )))
            }
            (None, Some(_)) => {
                return Err(TrainingError::Base(
                    "base tables given to a job without [iteration]".into(),
                ))
            }
            (Some(_), Some(b)) => {
                if b.first_k != 0 || b.offset != 0 {
                    return Err(TrainingError::Base(
                        "the tables are not the baseline's first step (pi_0)".into(),
                    ));
                }
                b.check_grid(&config.uav.roll_set_deg, 1)
                    .map_err(|e| TrainingError::Base(e.to_string()))?;
            }
        }
        match (&config.regression.decoupled_values, &decoupled) {
            (None, None) => {}
            (Some(name), None) => {
                return Err(TrainingError::Decoupled(format!(
                    "`{name}` names feature tables, but none were given"
                )))
            }
            (None, Some(_)) => {
                return Err(TrainingError::Decoupled(
                    "feature tables given to a job whose config has none".into(),
                ))
            }
            (Some(_), Some(d)) => {
                if d.first_k != 0 {
                    return Err(TrainingError::Decoupled(
                        "the tables do not start at step 0".into(),
                    ));
                }
                d.check_grid(&config.uav.roll_set_deg, config.timing.horizon)
                    .map_err(|e| TrainingError::Decoupled(e.to_string()))?;
            }
        }
        let kernel = TransitionKernel::new(config, lib);
        let mut mesh = Mesh::generate(config).map_err(|e| TrainingError::Mesh(e.to_string()))?;
        let layout = Partition::new(config, &mut mesh).map_err(|e| TrainingError::Mesh(e.to_string()))?;
        let eval = QEvaluator::with_partition(config, layout.clone()).with_decoupled(decoupled.clone());
        let designs = (0..layout.n_cells() as u32)
            .into_par_iter()
            .map_init(LassoWorkspace::default, |ws, cell| {
                CellDesign::new(ws, &mesh.points()[layout.cell_range(cell)])
                    .map_err(|e| TrainingError::Mesh(format!("cell {cell}: {e}")))
            })
            .collect::<Result<Vec<_>, _>>()?;
        let rp0 = RollPair([0, 0]);
        let point_cost = mesh
            .points()
            .iter()
            .map(|p| kernel.cost(CostKind::Barrier, &state_at(p, rp0)))
            .collect();
        Ok(TrainingContext {
            // Path-free: the policy's config and digest name the library by content.
            config: config.with_library_content(&lib.content_hash()),
            roll_library_hash: lib.content_hash(),
            kernel,
            mesh,
            layout,
            eval,
            designs,
            point_cost,
            decoupled,
            base,
        })
    }

    /// Terms per action of this job's `Q_k`: 36, or 38 with features.
    pub fn n_terms(&self) -> usize {
        N_BASIS + crate::decoupled::n_features(&self.config.regression)
    }

    pub fn partition(&self) -> &Partition {
        &self.layout
    }

    pub fn n_cells(&self) -> usize {
        self.partition().n_cells()
    }

    pub fn roll_pairs(&self) -> &[RollPair] {
        self.eval.sym.roll_pairs()
    }

    /// Every task of step `k`, in the canonical order (cell, roll pair,
    /// slot): the tasks of a cell run one after another wherever a lease
    /// or a thread takes a contiguous run of them, so they share the cell's
    /// basis columns in the fit workspace and its mesh points in cache.
    /// ([`Self::assemble`] sorts results by [`TaskKey`] whatever the
    /// order they come in.)
    pub fn tasks(&self, k: usize) -> Vec<TaskKey> {
        let mut out = Vec::new();
        for cell in 0..self.n_cells() as u32 {
            for (rpi, &rp) in self.roll_pairs().iter().enumerate() {
                for slot in 0..ACTION_SLOTS {
                    if slot_action(&self.eval.rolls, rp, slot).is_none() {
                        continue;
                    }
                    out.push(TaskKey {
                        k,
                        roll_pair: rpi,
                        slot,
                        cell,
                    });
                }
            }
        }
        out
    }

    /// The task's stream family, keyed by what the task *is* (step, roll
    /// values, action values, the cell's quadrant combination and place in
    /// it), not by dense indices: a reduction (symmetry mode) that keeps a
    /// task keeps its draws, so `exact` trains bit-identically to the part
    /// of `none` it keeps, and differences between modes come only from
    /// the states a reduction maps.
    pub fn task_stream(&self, key: TaskKey) -> StreamKey {
        let rp = self.roll_pairs()[key.roll_pair];
        // Under common random numbers every action of a point replays one
        // stream (u8::MAX is never a roll index).
        let a = match self.config.regression.common_random_numbers {
            true => [u8::MAX; 2],
            false => slot_action(&self.eval.rolls, rp, key.slot).map_or([u8::MAX; 2], |a| a.0),
        };
        let part = self.partition();
        let per = part.cells_per_combo() as u64;
        let (c1, c2) = part.cell_pair(key.cell);
        let global_cell = combo_index(part.cells(), c1, c2) as u64 * per + key.cell as u64 % per;
        StreamKey::new(
            self.config.seed,
            Purpose::Training,
            &[
                key.k as u64,
                rp.0[0] as u64,
                rp.0[1] as u64,
                a[0] as u64,
                a[1] as u64,
                global_cell,
            ],
        )
    }

    /// Number of (roll pair, action) combinations.
    pub fn n_combinations(&self) -> usize {
        self.roll_pairs()
            .iter()
            .map(|&rp| {
                (0..ACTION_SLOTS)
                    .filter(|&s| slot_action(&self.eval.rolls, rp, s).is_some())
                    .count()
            })
            .sum()
    }

    /// Transitions simulated by all tasks of step `k`.
    pub fn transitions(&self, k: usize) -> u64 {
        let per_point = match &self.config.iteration {
            Some(it) => it.horizon as u64,
            None => (self.config.timing.horizon - k) as u64,
        };
        per_point * self.mesh.len() as u64 * self.n_combinations() as u64
    }

    /// The pathwise costs `q_i` of a task, one per mesh point of its cell:
    /// `g_b(z_k)` plus `g_b` of every state reached through step K.
    /// `later[t - k - 1]` is `Q_t` for `t = k+1..K-1`.
    pub fn simulate(&self, key: TaskKey, later: &[StepQ]) -> Result<Vec<f64>, TrainingError> {
        let horizon = self.config.timing.horizon;
        if key.k >= horizon || key.roll_pair >= self.roll_pairs().len() || key.cell as usize >= self.n_cells()
        {
            return Err(TrainingError::BadTask(key));
        }
        if later.len() != horizon - key.k - 1
            || later
                .iter()
                .enumerate()
                .any(|(i, q)| q.k != key.k + 1 + i || q.n_terms() != self.n_terms())
        {
            return Err(TrainingError::MissingSteps(key.k));
        }
        let rp = self.roll_pairs()[key.roll_pair];
        let action = slot_action(&self.eval.rolls, rp, key.slot).ok_or(TrainingError::BadTask(key))?;
        let range = self.layout.cell_range(key.cell);
        let points = &self.mesh.points()[range.clone()];
        let n = points.len();
        let mut batch = StateBatch::at_points(points, rp);
        let skey = self.task_stream(key);
        let mut streams: Vec<Stream> = (0..n as u64).map(|i| skey.stream(i)).collect();
        let mut q: Vec<f64> = self.point_cost[range].to_vec();
        let mut costs = vec![0.0; n];
        let mut actions = vec![action; n];
        self.step_all(&mut batch, &actions, &mut streams, &mut costs, &mut q)?;
        for qt in later {
            self.eval.decide_all(qt, &batch, &mut actions);
            self.step_all(&mut batch, &actions, &mut streams, &mut costs, &mut q)?;
        }
        if let Some(it) = &self.config.iteration {
            // SPEC 7.2: after the task's action, the base policy for the
            // rest of the path (validated: a decoupled base is present).
            let base = self
                .base
                .as_deref()
                .ok_or_else(|| TrainingError::Base("no tables given".into()))?;
            for _ in 1..it.horizon {
                for (i, a) in actions.iter_mut().enumerate() {
                    *a = base.decide(&batch.get(i));
                }
                self.step_all(&mut batch, &actions, &mut streams, &mut costs, &mut q)?;
            }
        }
        Ok(q)
    }

    fn step_all(
        &self,
        batch: &mut StateBatch,
        actions: &[JointAction],
        streams: &mut [Stream],
        costs: &mut [f64],
        q: &mut [f64],
    ) -> Result<(), TrainingError> {
        // Actions come from U(r) by construction (the task's action or a
        // policy decision); a refusal would be a bug, reported, not hidden.
        self.kernel.step(
            &mut batch.as_mut_slice(),
            actions,
            streams,
            CostKind::Barrier,
            costs,
        )?;
        for (qi, c) in q.iter_mut().zip(costs.iter()) {
            *qi += c;
        }
        Ok(())
    }

    /// One task end to end: simulate, then fit.
    pub fn run_task(&self, key: TaskKey, later: &[StepQ]) -> Result<CellFit, TrainingError> {
        self.run_task_with(&mut LassoWorkspace::default(), key, later)
    }

    /// [`Self::run_task`] reusing a fit workspace (one per thread): the
    /// workspace is scratch only, so results do not depend on its history.
    pub fn run_task_with(
        &self,
        ws: &mut LassoWorkspace,
        key: TaskKey,
        later: &[StepQ],
    ) -> Result<CellFit, TrainingError> {
        let y = self.simulate(key, later)?;
        let range = self.layout.cell_range(key.cell);
        let chi = &self.mesh.points()[range];
        let design = self
            .designs
            .get(key.cell as usize)
            .ok_or(TrainingError::BadTask(key))?;
        let lambda = self.config.regression.lambda;
        match &self.decoupled {
            None => fit_cell_with_design(ws, design, chi, &y, lambda),
            Some(d) => {
                let f = self.features(d, key, chi)?;
                fit_cell_with_features(ws, design, chi, &y, &f, lambda)
            }
        }
        .map_err(|source| TrainingError::Fit { key, source })
    }

    /// The task's feature rows: `Q_unc` of each UAV's own action at step k
    /// (mesh points are states as they are: UAV j flies altitude j).
    fn features(
        &self,
        d: &DecoupledValues,
        key: TaskKey,
        chi: &[[f64; 7]],
    ) -> Result<Vec<[f64; N_FEATURES]>, TrainingError> {
        let rp = self.roll_pairs()[key.roll_pair];
        let action = slot_action(&self.eval.rolls, rp, key.slot).ok_or(TrainingError::BadTask(key))?;
        Ok(chi
            .iter()
            .map(|p| {
                let s = state_at(p, rp);
                std::array::from_fn(|j| {
                    let slot = (action.0[j] as usize + 1) - rp.0[j] as usize;
                    d.lookup(key.k, j, &s.uav[j], s.v)[slot]
                })
            })
            .collect())
    }

    /// Whether `key` is a task of step `k` of this job.
    pub fn is_task(&self, k: usize, key: TaskKey) -> bool {
        key.k == k
            && key.k < self.config.timing.horizon
            && key.roll_pair < self.roll_pairs().len()
            && (key.cell as usize) < self.n_cells()
            && slot_action(&self.eval.rolls, self.roll_pairs()[key.roll_pair], key.slot).is_some()
    }

    /// Assembles the fits of step `k` (one per task of `tasks(k)`, any
    /// order: they are summed in canonical task order, so the summary's bits
    /// do not depend on which worker finished first).
    pub fn assemble(&self, k: usize, fits: &[(TaskKey, CellFit)]) -> (StepQ, StepFitSummary) {
        let mut q = StepQ::zeros_with(k, self.roll_pairs().len(), self.n_cells(), self.n_terms());
        let (mut r2, mut min_r2, mut nnz, mut sd) = (0.0, f64::INFINITY, 0.0, 0.0);
        let mut sorted: Vec<&(TaskKey, CellFit)> = fits.iter().collect();
        sorted.sort_by_key(|(key, _)| *key);
        for (key, f) in sorted {
            q.set(key.roll_pair, key.cell as usize, key.slot, &f.terms());
            r2 += f.diag.r2;
            min_r2 = f64::min(min_r2, f.diag.r2);
            nnz += f.diag.nnz as f64;
            sd += f.diag.resid_sd;
        }
        let n = fits.len().max(1) as f64;
        let summary = StepFitSummary {
            k,
            fits: fits.len(),
            mean_r2: r2 / n,
            min_r2,
            mean_nnz: nnz / n,
            mean_resid_sd: sd / n,
        };
        (q, summary)
    }

    /// Runs every task of step `k` on the current rayon pool.
    pub fn run_step(
        &self,
        k: usize,
        later: &[StepQ],
        progress: &(dyn Fn(u64) + Sync),
    ) -> Result<(StepQ, StepFitSummary), TrainingError> {
        let tasks = self.tasks(k);
        let per_task = (self.config.timing.horizon - k) as u64 * self.config.partition.points_per_cell as u64;
        let fits: Vec<(TaskKey, CellFit)> = tasks
            .par_iter()
            .map_init(LassoWorkspace::default, |ws, &key| {
                let f = self.run_task_with(ws, key, later)?;
                progress(per_task);
                Ok((key, f))
            })
            .collect::<Result<_, TrainingError>>()?;
        Ok(self.assemble(k, &fits))
    }

    /// The whole backward pass, `k = K-1` down to 0. `on_step` sees each
    /// finished step (for checkpoints and progress).
    pub fn backward_pass(
        &self,
        progress: &(dyn Fn(u64) + Sync),
        on_step: &mut dyn FnMut(&StepQ, &StepFitSummary),
    ) -> Result<PolicyData, TrainingError> {
        let horizon = self.config.timing.horizon;
        let mut steps: Vec<StepQ> = Vec::with_capacity(horizon);
        let mut summaries = Vec::with_capacity(horizon);
        for k in (0..horizon).rev() {
            // `steps` holds Q_{k+1..K-1} in descending k; tasks want ascending.
            let later: Vec<StepQ> = steps.iter().rev().cloned().collect();
            let (q, s) = self.run_step(k, &later, progress)?;
            on_step(&q, &s);
            steps.push(q);
            summaries.push(s);
        }
        steps.reverse();
        summaries.reverse();
        Ok(self.policy(steps, summaries))
    }

    pub fn policy(&self, steps: Vec<StepQ>, fit_summary: Vec<StepFitSummary>) -> PolicyData {
        PolicyData {
            provenance: Provenance::of(&self.config, &self.roll_library_hash),
            config: self.config.clone(),
            partition: self.partition().spec(),
            steps,
            fit_summary,
            // The controller decides with Q_0 alone: step 0's tables.
            decoupled: self.decoupled.as_ref().map(|d| Arc::new(d.first_step())),
        }
    }
}

/// The coordinated policy as a backward-step problem: a task is a cell
/// fit, a step is `Q_k` with its fit summary in one `StepBlob`.
impl BackwardProblem for TrainingContext {
    type Task = TaskKey;
    type Record = FitRecord;
    type Result = CellFit;
    type Later = Vec<StepQ>;
    type Step = StepBlob;
    type Error = TrainingError;
    const KIND: JobKind = JobKind::Coordinated;

    fn horizon(&self) -> usize {
        self.config.timing.horizon
    }

    fn step_tasks(&self, k: usize) -> Vec<TaskKey> {
        self.tasks(k)
    }

    fn step_work(&self, k: usize) -> (u64, u64) {
        (self.transitions(k), self.tasks(k).len() as u64)
    }

    fn run_task(
        &self,
        ws: &mut LassoWorkspace,
        later: &Vec<StepQ>,
        task: TaskKey,
    ) -> Result<FitRecord, TrainingError> {
        self.run_task_with(ws, task, later)
            .map(|f| FitRecord::new(task, &f))
    }

    fn malform(record: &mut FitRecord) {
        record.coef.pop();
    }

    fn check(&self, k: usize, record: FitRecord) -> Result<(TaskKey, CellFit), TrainingError> {
        Ok((record.key, record.to_fit(self, k)?))
    }

    fn encode_checkpoint(k: usize, fits: Vec<(TaskKey, CellFit)>) -> Result<Vec<u8>, TrainingError> {
        Ok(FitBatch {
            k,
            fits: fits.iter().map(|(t, f)| FitRecord::new(*t, f)).collect(),
        }
        .to_bytes()?)
    }

    fn decode_checkpoint(&self, bytes: &[u8], k: usize) -> Result<Vec<(TaskKey, CellFit)>, TrainingError> {
        let batch = FitBatch::from_bytes(bytes)?;
        if batch.k != k {
            return Err(TrainingError::WrongStep { found: batch.k, k });
        }
        batch.fits.into_iter().map(|r| self.check(k, r)).collect()
    }

    fn commit_step(
        &self,
        k: usize,
        fits: BTreeMap<TaskKey, CellFit>,
    ) -> Result<CommittedStep<StepBlob>, TrainingError> {
        let fits: Vec<(TaskKey, CellFit)> = fits.into_iter().collect();
        let (q, summary) = self.assemble(k, &fits);
        let step = StepBlob { q, summary };
        let blob = step.to_bytes()?;
        Ok(CommittedStep {
            step,
            blob,
            parts: Vec::new(),
        })
    }

    fn decode_step(&self, k: usize, bytes: &[u8]) -> Result<StepBlob, TrainingError> {
        Ok(StepBlob::from_bytes(
            bytes,
            k,
            self.roll_pairs().len(),
            self.n_cells(),
        )?)
    }

    fn step_parts(_: &StepBlob) -> Vec<String> {
        Vec::new()
    }

    fn with_parts(&self, _: usize, step: StepBlob, _: Vec<Vec<u8>>) -> Result<StepBlob, TrainingError> {
        Ok(step)
    }

    fn policy(&self, steps: BTreeMap<usize, StepBlob>) -> Result<(String, Vec<u8>), TrainingError> {
        let (qs, summaries): (Vec<StepQ>, Vec<_>) = steps.into_values().map(|b| (b.q, b.summary)).unzip();
        let policy = TrainingContext::policy(self, qs, summaries);
        Ok((policy.digest(), policy.to_bytes()?))
    }
}

/// The state of a mesh point `chi` with roll pair `rp`.
#[inline]
pub fn state_at(chi: &[f64; 7], rp: RollPair) -> State {
    State {
        uav: [
            UavRel {
                x: chi[0],
                y: chi[1],
                psi: chi[2],
                roll: rp.0[0],
            },
            UavRel {
                x: chi[3],
                y: chi[4],
                psi: chi[5],
                roll: rp.0[1],
            },
        ],
        v: chi[6],
    }
}

/// A batch of finished tasks: the checkpoint blob of a step in progress.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct FitBatch {
    pub k: usize,
    pub fits: Vec<FitRecord>,
}

/// One task's fit in a serialisable form.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct FitRecord {
    pub key: TaskKey,
    pub coef: Vec<f64>,
    pub r2: f64,
    pub nnz: u32,
    pub resid_sd: f64,
    pub iterations: u32,
}

/// Why a fit record (from a worker or a checkpoint) is not acceptable.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum FitRecordError {
    #[error("task {0:?} is not a task of this step")]
    NotATask(TaskKey),
    #[error("task {key:?}: {got} coefficients (expected {expected})")]
    Coefficients {
        key: TaskKey,
        got: usize,
        expected: usize,
    },
    #[error("task {key:?}: non-finite {what}")]
    NonFinite { key: TaskKey, what: &'static str },
    #[error("task {key:?}: {what} = {value} is out of range")]
    OutOfRange {
        key: TaskKey,
        what: &'static str,
        value: f64,
    },
}

const MAGIC_FITS: &[u8; 8] = b"TANDEMF\x01";

impl FitRecord {
    pub fn new(key: TaskKey, f: &CellFit) -> Self {
        FitRecord {
            key,
            coef: f.terms(),
            r2: f.diag.r2,
            nnz: f.diag.nnz as u32,
            resid_sd: f.diag.resid_sd,
            iterations: f.diag.iterations as u32,
        }
    }

    /// Checks dimensions, finiteness and ranges, then converts. A record
    /// that passes is used as is: a task is a pure function, so a correct
    /// worker's bits are the only bits it can have.
    pub fn to_fit(&self, ctx: &TrainingContext, k: usize) -> Result<CellFit, FitRecordError> {
        let key = self.key;
        if !ctx.is_task(k, key) {
            return Err(FitRecordError::NotATask(key));
        }
        if self.coef.len() != ctx.n_terms() {
            return Err(FitRecordError::Coefficients {
                key,
                got: self.coef.len(),
                expected: ctx.n_terms(),
            });
        }
        let coef: [f64; N_BASIS] = std::array::from_fn(|i| self.coef[i]);
        let features = (ctx.n_terms() > N_BASIS).then(|| std::array::from_fn(|f| self.coef[N_BASIS + f]));
        if self.coef.iter().any(|c| !c.is_finite()) {
            return Err(FitRecordError::NonFinite {
                key,
                what: "coefficient",
            });
        }
        // R^2 may be negative for a penalised fit but never above 1.
        if !self.r2.is_finite() || self.r2 > 1.0 + 1e-9 {
            return Err(FitRecordError::OutOfRange {
                key,
                what: "r2",
                value: self.r2,
            });
        }
        if !self.resid_sd.is_finite() || self.resid_sd < 0.0 {
            return Err(FitRecordError::OutOfRange {
                key,
                what: "resid_sd",
                value: self.resid_sd,
            });
        }
        if self.nnz as usize >= N_BASIS {
            return Err(FitRecordError::OutOfRange {
                key,
                what: "nnz",
                value: self.nnz as f64,
            });
        }
        Ok(CellFit {
            coef,
            features,
            diag: FitDiagnostics {
                r2: self.r2,
                nnz: self.nnz as usize,
                resid_sd: self.resid_sd,
                iterations: self.iterations as usize,
            },
        })
    }
}

impl FitBatch {
    pub fn to_bytes(&self) -> Result<Vec<u8>, crate::rmc::policy::PolicyError> {
        crate::rmc::policy::encode(MAGIC_FITS, self)
    }

    pub fn from_bytes(bytes: &[u8]) -> Result<Self, crate::rmc::policy::PolicyError> {
        crate::rmc::policy::decode(MAGIC_FITS, bytes)
    }
}
