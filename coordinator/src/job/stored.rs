//! A finished job read back from the store by reference (`JOB[@VERSION]`):
//! its manifest, and its policy of the kind asked for, verified (kind,
//! completeness, blob hash, content checks, digest against the manifest).
//! A job's inputs from other jobs are read through here, and so are the
//! CLI's commands that read a policy.

use anyhow::{anyhow, bail, Context, Result};
use tandem::rmc::policy::PolicyData;
use tandem::store::{JobKind, Manifest, PolicyStore};
use tandem::uncoordinated::UncoordinatedPolicy;

/// Splits `JOB[@VERSION]`.
pub fn parse_job_ref(s: &str) -> Result<(&str, Option<u64>)> {
    match s.split_once('@') {
        None => Ok((s, None)),
        Some((job, v)) => {
            let v: u64 = v
                .parse()
                .map_err(|_| anyhow!("`{s}`: version after '@' must be a manifest number"))?;
            Ok((job, Some(v)))
        }
    }
}

/// The manifest a job reference names: `@VERSION`, or the job's newest.
pub async fn manifest(store: &PolicyStore, job_ref: &str) -> Result<Manifest> {
    let (job, version) = parse_job_ref(job_ref)?;
    match version {
        Some(v) => Ok(store.manifest(job, v).await?),
        None => store
            .latest(job)
            .await?
            .ok_or_else(|| anyhow!("job `{job}` not found in {}", store.url())),
    }
}

/// A job kind's finished policy as the store holds it: what one loader
/// needs to refuse the wrong kind, an unfinished job or a damaged blob.
pub trait StoredPolicy: Sized {
    const KIND: JobKind;
    /// How the manifest's job is named in the "not complete" error.
    const LABEL: &'static str;
    /// Why `m`, a job of another kind, is refused, and what to do instead.
    fn wrong_kind(m: &Manifest) -> String;
    /// The command that resumes `job`.
    fn resume(job: &str) -> String;
    fn decode(bytes: &[u8]) -> Result<Self>;
    fn digest(&self) -> String;
}

impl StoredPolicy for PolicyData {
    const KIND: JobKind = JobKind::Coordinated;
    const LABEL: &'static str = "job";
    fn wrong_kind(m: &Manifest) -> String {
        format!(
            "job `{}` is an {} baseline job, not a coordinated policy: evaluate it with `tandem eval --job COORDINATED_JOB --uncoordinated {}`",
            m.job, m.kind, m.job
        )
    }
    fn resume(job: &str) -> String {
        format!("tandem train --resume --job {job}")
    }
    fn decode(bytes: &[u8]) -> Result<Self> {
        Ok(PolicyData::from_bytes(bytes)?)
    }
    fn digest(&self) -> String {
        PolicyData::digest(self)
    }
}

impl StoredPolicy for UncoordinatedPolicy {
    const KIND: JobKind = JobKind::Uncoordinated;
    const LABEL: &'static str = "uncoordinated job";
    fn wrong_kind(m: &Manifest) -> String {
        format!(
            "job `{}` is a {} job, not an uncoordinated baseline (train one with `tandem train --baseline uncoordinated --job NAME`)",
            m.job, m.kind
        )
    }
    fn resume(job: &str) -> String {
        format!("tandem train --baseline uncoordinated --resume --job {job}")
    }
    fn decode(bytes: &[u8]) -> Result<Self> {
        Ok(UncoordinatedPolicy::from_bytes(bytes)?)
    }
    fn digest(&self) -> String {
        UncoordinatedPolicy::digest(self)
    }
}

/// The complete policy of a job reference, of kind `P`, verified (blob
/// hash, content checks, digest against the manifest).
pub async fn load_stored<P: StoredPolicy>(store: &PolicyStore, job_ref: &str) -> Result<(Manifest, P)> {
    let m = manifest(store, job_ref).await?;
    if m.kind != P::KIND {
        bail!("{}", P::wrong_kind(&m));
    }
    let Some(hex) = &m.policy_blob else {
        bail!(
            "{} `{}` manifest {} is not complete: {} steps committed (resume it with `{}`)",
            P::LABEL,
            m.job,
            m.version,
            m.steps.len(),
            P::resume(&m.job)
        );
    };
    let bytes = store.get_blob_sized(hex, m.size_of(hex)).await?;
    let p = P::decode(&bytes).with_context(|| format!("policy blob {hex} of job `{}`", m.job))?;
    let digest = p.digest();
    if m.policy_digest.as_deref() != Some(digest.as_str()) {
        bail!(
            "policy blob {hex} of job `{}`: content digest {digest} does not match the manifest's",
            m.job
        );
    }
    Ok((m, p))
}
