//! Opening a job in the store: its inputs resolved
//! ([`resolve_inputs`]) and stored, its newest manifest
//! found (or a fresh one made) under the start mode's rules, a damaged
//! policy blob noticed, and the job lease taken.

use super::inputs::{resolve_inputs, ResolvedInputs};
use anyhow::{bail, Result};
use std::collections::BTreeMap;
use std::time::Duration;
use tandem::rmc::policy::config_hash;
use tandem::store::job_lease::JobLease;
use tandem::store::{JobKind, Manifest, PolicyStore, MANIFEST_SCHEMA};
use tandem::{Config, RollLibrary};

/// How a train command treats an existing job of the same name.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StartMode {
    /// Start a new job; an existing one with other inputs is an error (one
    /// that is complete with the same inputs is reported as done).
    New,
    /// Continue an existing job; a missing one is an error.
    Resume,
    /// Continue the job if it exists, else start it (restarts under an
    /// orchestrator).
    ResumeIfExists,
}

/// The job's inputs resolved and stored, and its newest manifest (a
/// fresh one if new).
pub struct OpenedJob {
    pub manifest: Manifest,
    /// What the job's context is built from.
    pub inputs: ResolvedInputs,
    /// This coordinator's hold on the job; `None` when the job is complete
    /// (nothing will be written).
    pub lease: Option<JobLease>,
}

/// How long a coordinator's job lease lasts without renewal (renewed every
/// third of it): a coordinator that dies on another host locks the job
/// for at most this long.
pub const JOB_LEASE_TTL: Duration = Duration::from_secs(30);

/// Resolves the job's inputs (`cfg`, `lib` and what `cfg` takes from
/// other jobs, refused for a `kind` that does not take it), stores them,
/// and finds or creates the job's manifest.
pub async fn open_job(
    store: &PolicyStore,
    job: &str,
    cfg: &Config,
    lib: &RollLibrary,
    kind: JobKind,
    mode: StartMode,
) -> Result<OpenedJob> {
    // Every input resolved to content first: a dependency's blob is
    // stored before the config naming it.
    let inputs = resolve_inputs(store, cfg, lib, kind).await?;
    let lib = &inputs.library;
    // The stored config names an imported library by content, not path.
    let cfg = &inputs.stored_config();
    // Inputs first, so a manifest never names a blob that is not there.
    let config_blob = store.put_blob(cfg.to_toml().as_bytes()).await?;
    let roll_library_blob = store.put_blob(lib.to_csv().as_bytes()).await?;
    let latest = store.latest(job).await?;
    let same_inputs = |m: &Manifest| m.config_blob == config_blob && m.roll_library_blob == roll_library_blob;
    if let Some(m) = latest.as_ref().filter(|m| m.kind != kind) {
        let flag = match m.kind {
            JobKind::Coordinated => "without --baseline",
            JobKind::Uncoordinated => "with --baseline uncoordinated",
        };
        let a = |k: JobKind| match k {
            JobKind::Coordinated => "a coordinated",
            JobKind::Uncoordinated => "an uncoordinated",
        };
        bail!(
            "job `{job}` in {} is {} job, not {} one: train it {flag}, or choose another --job",
            store.url(),
            a(m.kind),
            a(kind)
        );
    }
    // A complete job whose policy blob is damaged is rebuilt from its
    // committed steps (bit-identical, so the digest is kept), not reported
    // as complete while every command that reads the policy fails.
    let mut rebuilding = false;
    let latest = match latest {
        Some(mut m) if m.policy_digest.is_some() => {
            let hex = m.policy_blob.clone().unwrap_or_default();
            match store.get_blob(&hex).await {
                Ok(_) => Some(m),
                Err(e) if e.is_damage() => {
                    tracing::warn!(job, error = %e, "the policy blob is unreadable; rebuilding it from the committed steps");
                    m.policy_blob = None;
                    m.policy_digest = None;
                    rebuilding = true;
                    Some(m)
                }
                Err(e) => return Err(e.into()),
            }
        }
        other => other,
    };
    let manifest = match (latest, mode) {
        // Same inputs, already complete: nothing to do (re-running the
        // README's command is harmless).
        (Some(m), StartMode::New) if m.policy_digest.is_some() && same_inputs(&m) => m,
        // A rebuild of a damaged policy (only its blob was cleared above).
        (Some(m), StartMode::New) if rebuilding && same_inputs(&m) => m,
        (Some(m), StartMode::New) => bail!(
            "job `{job}` already exists in {} (manifest version {}, {}); pass --resume to continue it or choose another --job",
            store.url(),
            m.version,
            if m.policy_digest.is_some() { "complete, other inputs" } else { "in progress" }
        ),
        (None, StartMode::Resume) => bail!("--resume: job `{job}` not found in {}", store.url()),
        (Some(m), StartMode::Resume | StartMode::ResumeIfExists) => {
            check_resume(store, &m, cfg, &config_blob, &roll_library_blob, lib).await?;
            m
        }
        (None, StartMode::New | StartMode::ResumeIfExists) => Manifest {
            schema: MANIFEST_SCHEMA,
            job: job.to_string(),
            version: 0,
            kind,
            config_blob,
            roll_library_blob,
            roll_library_hash: lib.content_hash(),
            steps: BTreeMap::new(),
            policy_blob: None,
            policy_digest: None,
            in_progress: None,
        },
    };
    let lease = match manifest.policy_digest {
        Some(_) => None,
        None => Some(JobLease::acquire(store, job, JOB_LEASE_TTL).await?),
    };
    Ok(OpenedJob {
        manifest,
        inputs,
        lease,
    })
}

/// A resume must use exactly the inputs the job started with.
async fn check_resume(
    store: &PolicyStore,
    m: &Manifest,
    cfg: &Config,
    config_blob: &str,
    roll_library_blob: &str,
    lib: &RollLibrary,
) -> Result<()> {
    if m.config_blob != config_blob {
        let old = store.get_blob(&m.config_blob).await?;
        let old = Config::from_toml_bytes(old, &format!("stored config blob {}", m.config_blob))?;
        let diff = old.diff(cfg).join("; ");
        bail!(
            "--resume: the config differs from the one job `{}` started with ({diff}); config hash {} vs {}",
            m.job,
            config_hash(&old),
            config_hash(cfg)
        );
    }
    if m.roll_library_blob != roll_library_blob || m.roll_library_hash != lib.content_hash() {
        bail!(
            "--resume: the roll library differs from the one job `{}` started with (hash {} vs {})",
            m.job,
            m.roll_library_hash,
            lib.content_hash()
        );
    }
    Ok(())
}
