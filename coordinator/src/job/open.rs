//! Opening a job in the store: its inputs resolved
//! ([`resolve_inputs`]) and stored, its newest manifest
//! found (or a fresh one made) under the start mode's rules (damaged
//! manifests above the newest intact one skipped), a complete job's
//! damaged objects noticed (so they are repaired), and the job lease taken.

use super::inputs::{resolve_inputs, ResolvedInputs};
use super::verify::{check_objects, first_failure};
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
    /// The digest a complete job being repaired had: the repaired policy
    /// must have it (the job is deterministic), or nothing is committed.
    pub expected_digest: Option<String>,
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
    let (toml, csv) = (cfg.to_toml(), lib.to_csv());
    let (config_len, library_len) = (toml.len(), csv.len());
    let config_blob = store.put_blob(toml.as_bytes()).await?;
    let roll_library_blob = store.put_blob(csv.as_bytes()).await?;
    // The newest intact manifest: those above it that are damaged
    // (truncated, relabelled) are skipped, and set aside below once the job
    // is held, so the next commit continues the intact history.
    let found = store.latest_intact(job).await?;
    let manifest_damaged = !found.damaged.is_empty();
    for (v, e) in &found.damaged {
        let from = found
            .manifest
            .as_ref()
            .map_or("the start".to_string(), |m| format!("manifest {}", m.version));
        tracing::warn!(job, error = %e, "manifest {v} is damaged; continuing from {from}");
    }
    let latest = found.manifest.clone();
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
    // A complete job with a damaged object (a step, a step's table, the
    // policy; inputs were rewritten above) or a damaged manifest above it
    // is repaired, not reported as complete while verify reports damage:
    // the damaged steps are trained again and the policy assembled again
    // (bit-identical, so the digest is kept; the driver checks it).
    let mut rebuilding = false;
    let mut expected_digest = None;
    let latest = match latest {
        Some(mut m) if m.policy_digest.is_some() => {
            let checked = check_objects(store, &m).await;
            first_failure(&checked)?;
            for f in &checked.bad {
                tracing::warn!(job, object = %f.what, error = %f.error, "damaged; training it again bit for bit");
            }
            if !checked.bad.is_empty() || manifest_damaged {
                expected_digest = m.policy_digest.take();
                m.policy_blob = None;
                rebuilding = true;
            }
            Some(m)
        }
        other => other,
    };
    let manifest = match (latest, mode) {
        // Same inputs, already complete: nothing to do (re-running the
        // README's command is harmless).
        (Some(m), StartMode::New) if m.policy_digest.is_some() && same_inputs(&m) => m,
        // A repair of a complete job (its policy was cleared above), or a
        // job whose newest manifest was damaged: the same command goes on.
        (Some(m), StartMode::New) if (rebuilding || manifest_damaged) && same_inputs(&m) => m,
        (Some(m), StartMode::New) => bail!(
            "job `{job}` already exists in {} (manifest version {}, {}); pass --resume to continue it or choose another --job",
            store.url(),
            m.version,
            if m.policy_digest.is_some() { "complete, other inputs" } else { "in progress" }
        ),
        (None, StartMode::Resume) if !manifest_damaged => {
            bail!("--resume: job `{job}` not found in {}", store.url())
        }
        (Some(m), StartMode::Resume | StartMode::ResumeIfExists) => {
            check_resume(store, &m, cfg, &config_blob, &roll_library_blob, lib).await?;
            m
        }
        // No intact manifest (every one damaged, set aside below): the job
        // starts again from its inputs.
        (None, _) => Manifest {
            schema: MANIFEST_SCHEMA,
            job: job.to_string(),
            version: 0,
            kind,
            config_blob: config_blob.clone(),
            roll_library_blob: roll_library_blob.clone(),
            roll_library_hash: lib.content_hash(),
            steps: BTreeMap::new(),
            policy_blob: None,
            policy_digest: None,
            in_progress: None,
            sizes: BTreeMap::new(),
        },
    };
    let mut manifest = manifest;
    if same_inputs(&manifest) {
        manifest.record_size(&config_blob, config_len);
        manifest.record_size(&roll_library_blob, library_len);
    }
    let lease = match manifest.policy_digest {
        Some(_) => None,
        None => Some(JobLease::acquire(store, job, JOB_LEASE_TTL).await?),
    };
    // Damaged manifests leave the commit log (kept beside it) once the job
    // is held, so the log is the intact history again and the next commit
    // takes the first damaged one's number.
    if lease.is_some() {
        for (v, _) in &found.damaged {
            let aside = store.set_aside(job, *v).await?;
            tracing::warn!(job, "damaged manifest {v} moved to {aside}");
        }
    }
    Ok(OpenedJob {
        manifest,
        inputs,
        lease,
        expected_digest,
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
