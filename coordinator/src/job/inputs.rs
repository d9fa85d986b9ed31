//! A job's inputs as the coordinator names them.

use anyhow::{bail, Result};
use tandem::store::JobKind;
use tandem::Config;

/// What the job hands every worker at registration (the wire form is the
/// service's business).
#[derive(Debug, Clone, PartialEq)]
pub struct JobInputs {
    pub job: String,
    /// The store URL workers are told to open.
    pub store_url: String,
    pub config_blob: String,
    pub roll_library_blob: String,
    pub roll_library_hash: String,
    pub kind: JobKind,
}

/// Refuses a baseline whose model fields differ from `cfg`'s, naming
/// them; `what` is the flag or field that chose it, `whose` the job it
/// serves ("the evaluated job's").
pub fn same_model(what: &str, baseline: &Config, cfg: &Config, whose: &str) -> Result<()> {
    let differ = baseline.model_differences(cfg);
    if !differ.is_empty() {
        bail!(
            "{what}: its model differs from {whose} ({}; uncoordinated -> coordinated): train the baseline on the same model",
            differ.join("; ")
        );
    }
    Ok(())
}
