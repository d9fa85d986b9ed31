//! A job's inputs as the coordinator names them.

use tandem::store::JobKind;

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
