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

mod controller;
mod evaluator;
mod format;
mod schema;
mod slots;
mod step_q;

pub use crate::model::provenance::{config_hash, Provenance};
pub use controller::Controller;
pub use evaluator::{OutOfDomain, QEvaluator};
pub use format::{
    file_sha256, open_policy_file, DeployedPolicy, PolicyData, StepBlob, StepFitSummary,
    MAX_POLICY_FILE_BYTES,
};
pub(crate) use schema::{decode, encode};
pub use schema::{PolicyError, LEGACY_SCHEMA, POLICY_SCHEMA};
pub use slots::{action_slot, slot_action, ACTION_SLOTS};
pub use step_q::StepQ;

#[cfg(test)]
mod tests;
