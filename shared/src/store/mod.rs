//! The policy store on object storage (object_store crate).
//!
//! Layout (the distributed issue extends it, never breaks it):
//!
//! ```text
//! blobs/sha256/<hex>                      immutable, content-addressed
//! jobs/<job>/manifest/<20-digit n>.json   commit log; written with
//!                                         PutMode::Create: the name is the
//!                                         commit point, a lost race re-reads
//! jobs/<job>/damaged/<20-digit n>.json    damaged manifests set aside by a
//!                                         resume (kept)
//! ```
//!
//! A manifest names the job inputs (config TOML and roll library CSV blobs),
//! the committed backward steps (k -> `StepQ` blob), the checkpointed task
//! results of the step in progress (a list of checkpoint blobs, each a batch
//! of cell fits) and, once complete, the policy blob and its content digest. Every read verifies the SHA-256 of
//! a blob; a mismatch is an error naming the object. The newest manifest is
//! the job's state.

pub(crate) mod codec;
pub mod job_lease;

use bytes::Bytes;
use object_store::local::LocalFileSystem;
use object_store::memory::InMemory;
use object_store::path::Path;
use object_store::{ObjectStore, ObjectStoreExt, PutMode, PutOptions, PutPayload};
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use std::collections::BTreeMap;
use std::sync::Arc;

/// Manifest schema version written by this build (2 added `in_progress`,
/// 3 added `kind`, older manifests are coordinated jobs; 4 added `sizes`,
/// the byte size of every blob it names, older blobs are read under
/// [`MAX_BLOB_BYTES`]).
pub const MANIFEST_SCHEMA: u32 = 4;
/// Oldest manifest schema this build still reads.
pub const MANIFEST_SCHEMA_MIN: u32 = 1;

/// Largest manifest read: a manifest names a job's inputs, its steps and
/// the checkpoints of one step (about 80 bytes each), far below this.
pub const MAX_MANIFEST_BYTES: u64 = 16 << 20;

/// Largest blob read whose size no manifest records (a schema 1-3
/// manifest's blobs, and a worker's reads by content hash): far above any
/// policy, step or table blob, and a bound on what one object can make the
/// process allocate.
pub const MAX_BLOB_BYTES: u64 = 4 << 30;

/// Largest small object read (job-lease records, the `latest` pointer).
pub const MAX_SMALL_OBJECT_BYTES: u64 = 64 << 10;

#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    #[error("store {url}: {msg}")]
    Open { url: String, msg: String },
    #[error("object {path}: {source}")]
    Object {
        path: String,
        #[source]
        source: object_store::Error,
    },
    #[error("object {path} is corrupt: content hash {found} does not match its name")]
    Corrupt { path: String, found: String },
    #[error("object {path} has {found} bytes where {expected} bytes are expected")]
    WrongSize { path: String, found: u64, expected: u64 },
    #[error("object {path} has {found} bytes, more than the {limit} bytes this build reads for it")]
    TooLarge { path: String, found: u64, limit: u64 },
    #[error("object {path} is not a valid manifest: {msg}")]
    BadManifest { path: String, msg: String },
    #[error(
        "object {path} is a manifest of schema {schema}; this build reads schemas {MANIFEST_SCHEMA_MIN}..={MANIFEST_SCHEMA} (written by a newer tandem?)"
    )]
    ManifestSchema { path: String, schema: u64 },
    #[error("job name {0} is invalid: use 1 to {MAX_JOB_NAME} letters, digits, '-', '_' or '.', not starting with '.'")]
    BadJobName(String),
    #[error("job `{job}` has no manifest version {version}")]
    NoVersion { job: String, version: u64 },
    #[error("job `{0}` not found in the store")]
    NoJob(String),
    #[error("manifest {version} of job `{job}` was committed concurrently by another writer")]
    Conflict { job: String, version: u64 },
}

impl StoreError {
    /// An object that is corrupt or gone (not a store that cannot be
    /// reached): what rebuilding it from the job's other objects repairs.
    pub fn is_damage(&self) -> bool {
        matches!(
            self,
            StoreError::Corrupt { .. }
                | StoreError::WrongSize { .. }
                | StoreError::Object {
                    source: object_store::Error::NotFound { .. },
                    ..
                }
        )
    }

    /// A manifest that cannot be this job's commit at its name: not a
    /// manifest at all (truncated, bit rot), or one naming another job or
    /// version or inputs than the job's history (relabelled). Not a
    /// manifest of a newer schema, which is intact but not for this build.
    pub fn is_damaged_manifest(&self) -> bool {
        matches!(self, StoreError::BadManifest { .. } | StoreError::TooLarge { .. })
    }
}

/// What a job trains. A coordinated job's steps are `StepQ` blobs and its
/// policy a `PolicyData`; an uncoordinated job's (SPEC 7 baseline) steps are
/// `uncoordinated::StepTables` index blobs naming one `ValueTable` blob per
/// altitude, and its policy an `UncoordinatedPolicy`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum JobKind {
    /// Schemas 1 and 2 have no `kind`: every such job is coordinated.
    #[default]
    Coordinated,
    Uncoordinated,
}

impl std::fmt::Display for JobKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            JobKind::Coordinated => "coordinated",
            JobKind::Uncoordinated => "uncoordinated",
        })
    }
}

/// One committed state of a job.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Manifest {
    pub schema: u32,
    pub job: String,
    pub version: u64,
    /// What the job trains (absent before schema 3: coordinated).
    #[serde(default)]
    pub kind: JobKind,
    /// Blob of the resolved config TOML.
    pub config_blob: String,
    /// Blob of the roll library CSV.
    pub roll_library_blob: String,
    pub roll_library_hash: String,
    /// Committed backward steps: k -> blob of the encoded `StepQ`
    /// (coordinated) or of the step's `StepTables` index (uncoordinated).
    pub steps: BTreeMap<usize, String>,
    /// The complete policy (all steps), once the backward pass is done.
    pub policy_blob: Option<String>,
    pub policy_digest: Option<String>,
    /// Checkpointed task results of the step being trained, if any.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub in_progress: Option<StepProgress>,
    /// Byte size of each blob this manifest (or a step it names) names, by
    /// content hash (schema 4; absent before: such blobs are read under
    /// [`MAX_BLOB_BYTES`]).
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub sizes: BTreeMap<String, u64>,
}

impl Manifest {
    /// Records the size of blob `hex`.
    pub fn record_size(&mut self, hex: &str, len: usize) {
        self.sizes.insert(hex.to_string(), len as u64);
    }

    /// The recorded size of blob `hex`, if this manifest has one.
    pub fn size_of(&self, hex: &str) -> Option<u64> {
        self.sizes.get(hex).copied()
    }
}

/// Why `next` cannot be the commit after `prev` of the same job, or `None`:
/// a job's inputs and kind never change, a committed step is never
/// dropped or renamed (a repaired step is rewritten under its name), and a
/// policy digest once committed is never replaced by another. What a manifest of another job
/// relabelled as this one's breaks.
pub fn lineage_break(prev: &Manifest, next: &Manifest) -> Option<String> {
    let differs = |what: &str, a: &str, b: &str| {
        Some(format!(
            "names {what} {b}, where manifest {} of the job names {a}: another job's manifest?",
            prev.version
        ))
    };
    if prev.kind != next.kind {
        return differs("kind", &prev.kind.to_string(), &next.kind.to_string());
    }
    if prev.config_blob != next.config_blob {
        return differs("config blob", &prev.config_blob, &next.config_blob);
    }
    if prev.roll_library_blob != next.roll_library_blob {
        return differs(
            "roll library blob",
            &prev.roll_library_blob,
            &next.roll_library_blob,
        );
    }
    for (k, hex) in &prev.steps {
        match next.steps.get(k) {
            Some(h) if h == hex => {}
            other => {
                return differs(
                    &format!("step {k} as"),
                    hex,
                    other.map_or("nothing", |h| h.as_str()),
                );
            }
        }
    }
    // A repair clears the policy until it is assembled again (with the
    // digest it had), so only a different digest breaks the history.
    match (&prev.policy_digest, &next.policy_digest) {
        (Some(a), Some(b)) if a != b => differs("policy digest", a, b),
        _ => None,
    }
}

/// The newest intact manifest of a job and the damaged ones above it.
#[derive(Debug)]
pub struct Latest {
    /// The newest manifest that reads back and continues the job's
    /// history; `None` if there is none.
    pub manifest: Option<Manifest>,
    /// Manifests newer than it that do not (newest first): their version
    /// and why.
    pub damaged: Vec<(u64, StoreError)>,
}

impl Latest {
    /// The highest manifest version taken, intact or not (until the
    /// damaged ones are [set aside](PolicyStore::set_aside)).
    pub fn top_version(&self) -> u64 {
        let intact = self.manifest.as_ref().map_or(0, |m| m.version);
        self.damaged.iter().map(|d| d.0).fold(intact, u64::max)
    }
}

/// Task results of one unfinished backward step, as checkpoint blobs
/// (each an encoded `training::FitBatch`, or `uncoordinated::ChunkBatch`
/// for an uncoordinated job); together they never hold the
/// same task twice with different bits, because a task is a pure function.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StepProgress {
    pub k: usize,
    pub checkpoints: Vec<String>,
}

/// A handle on the store.
#[derive(Debug, Clone)]
pub struct PolicyStore {
    inner: Arc<dyn ObjectStore>,
    url: String,
}

/// Hex SHA-256 of bytes.
pub fn sha256_hex(bytes: &[u8]) -> String {
    hex::encode(Sha256::digest(bytes))
}

/// Longest job name, bytes: it is part of every object key.
pub const MAX_JOB_NAME: usize = 128;

fn check_job(job: &str) -> Result<(), StoreError> {
    let ok = !job.is_empty()
        && job.len() <= MAX_JOB_NAME
        && !job.starts_with('.')
        && job
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || matches!(c, '-' | '_' | '.'));
    if ok {
        Ok(())
    } else if job.chars().count() > 40 {
        // A long name is shown by its start and length, not echoed whole.
        let head: String = job.chars().take(24).collect();
        Err(StoreError::BadJobName(format!(
            "`{head}...` ({} bytes)",
            job.len()
        )))
    } else {
        Err(StoreError::BadJobName(format!("`{job}`")))
    }
}

/// Why `b` has no credentials, or `None` if it has a source: the ones
/// `AmazonS3Builder::build` tries, in its order. Without any it falls back
/// to the EC2 instance metadata endpoint and, off EC2, the first request
/// fails with that endpoint's raw error; so the fallback is used only when
/// asked for with `AWS_METADATA_ENDPOINT`.
fn s3_credentials_missing(b: &object_store::aws::AmazonS3Builder) -> Option<String> {
    use object_store::aws::AmazonS3ConfigKey as K;
    let set = |k: K| b.get_config_value(&k).is_some_and(|v| !v.is_empty());
    let skip = b.get_config_value(&K::SkipSignature).is_some_and(|v| v == "true");
    let fix = "set AWS_ACCESS_KEY_ID and AWS_SECRET_ACCESS_KEY (plus AWS_SESSION_TOKEN for temporary \
               credentials), or AWS_WEB_IDENTITY_TOKEN_FILE with AWS_ROLE_ARN, or \
               AWS_CONTAINER_CREDENTIALS_RELATIVE_URI, or AWS_CONTAINER_CREDENTIALS_FULL_URI with \
               AWS_CONTAINER_AUTHORIZATION_TOKEN_FILE; on EC2 with an instance role set \
               AWS_METADATA_ENDPOINT=http://169.254.169.254; for a public bucket AWS_SKIP_SIGNATURE=true";
    let pair = |a: K, an: &str, b: K, bn: &str| match (set(a), set(b)) {
        (true, false) => Some(format!("{an} is set but {bn} is not")),
        (false, true) => Some(format!("{bn} is set but {an} is not")),
        _ => None,
    };
    let half = pair(
        K::AccessKeyId,
        "AWS_ACCESS_KEY_ID",
        K::SecretAccessKey,
        "AWS_SECRET_ACCESS_KEY",
    )
    .or_else(|| {
        pair(
            K::WebIdentityTokenFile,
            "AWS_WEB_IDENTITY_TOKEN_FILE",
            K::RoleArn,
            "AWS_ROLE_ARN",
        )
    })
    .or_else(|| {
        pair(
            K::ContainerCredentialsFullUri,
            "AWS_CONTAINER_CREDENTIALS_FULL_URI",
            K::ContainerAuthorizationTokenFile,
            "AWS_CONTAINER_AUTHORIZATION_TOKEN_FILE",
        )
    });
    let any = skip
        || (set(K::AccessKeyId) && set(K::SecretAccessKey))
        || (set(K::WebIdentityTokenFile) && set(K::RoleArn))
        || set(K::ContainerCredentialsRelativeUri)
        || (set(K::ContainerCredentialsFullUri) && set(K::ContainerAuthorizationTokenFile))
        || set(K::MetadataEndpoint);
    if any {
        return None;
    }
    let why = half.unwrap_or_else(|| "AWS_ACCESS_KEY_ID and AWS_SECRET_ACCESS_KEY are not set".into());
    Some(format!("no S3 credentials: {why}; {fix}"))
}

impl PolicyStore {
    /// Opens `file:///abs/dir`, `memory://`, `s3://bucket[/prefix]`, or a
    /// plain directory path (created if absent).
    ///
    /// S3 settings come from the usual AWS environment variables
    /// (`AWS_ACCESS_KEY_ID`, `AWS_SECRET_ACCESS_KEY`, `AWS_REGION`,
    /// `AWS_ENDPOINT_URL` for S3-compatible servers, `AWS_ALLOW_HTTP=true`
    /// for plain http); requests are path-style unless
    /// `AWS_VIRTUAL_HOSTED_STYLE_REQUEST=true`.
    /// Opens (for a local path: creating the directory) the store at
    /// `location`: what a job that writes needs.
    pub fn open(location: &str) -> Result<Self, StoreError> {
        Self::open_with(location, true)
    }

    /// Opens a store that must already exist: what read-only commands
    /// need, so a mistyped local path is an error that says so instead of
    /// a new, empty store directory.
    pub fn open_existing(location: &str) -> Result<Self, StoreError> {
        Self::open_with(location, false)
    }

    fn open_with(location: &str, create: bool) -> Result<Self, StoreError> {
        let err = |msg: String| StoreError::Open {
            url: location.to_string(),
            msg,
        };
        if location.trim().is_empty() {
            return Err(StoreError::Open {
                url: "\"\"".into(),
                msg: "empty: give a directory, file:///dir or s3://bucket/prefix".into(),
            });
        }
        let inner: Arc<dyn ObjectStore> = if location == "memory://" {
            Arc::new(InMemory::new())
        } else if let Some(rest) = location.strip_prefix("s3://") {
            let (bucket, prefix) = rest.split_once('/').unwrap_or((rest, ""));
            if bucket.is_empty() {
                return Err(err("s3:// URLs need a bucket (s3://bucket/prefix)".into()));
            }
            let mut b = object_store::aws::AmazonS3Builder::from_env().with_bucket_name(bucket);
            if let Some(missing) = s3_credentials_missing(&b) {
                return Err(err(missing));
            }
            // Local S3-compatible servers (MinIO, moto) often lack a region.
            if std::env::var_os("AWS_REGION").is_none() && std::env::var_os("AWS_DEFAULT_REGION").is_none() {
                b = b.with_region("us-east-1");
            }
            let s3 = b.build().map_err(|e| err(e.to_string()))?;
            let prefix = prefix.trim_matches('/');
            if prefix.is_empty() {
                Arc::new(s3)
            } else {
                Arc::new(object_store::prefix::PrefixStore::new(s3, prefix))
            }
        } else {
            let dir = if let Some(rest) = location.strip_prefix("file://") {
                if !rest.starts_with('/') {
                    return Err(err("file:// URLs need an absolute path (file:///dir)".into()));
                }
                std::path::PathBuf::from(rest)
            } else if location.contains("://") {
                return Err(err(
                    "unsupported scheme (this build knows file://, s3:// and memory://)".into(),
                ));
            } else {
                std::path::PathBuf::from(location)
            };
            if create {
                std::fs::create_dir_all(&dir).map_err(|e| err(format!("cannot create directory: {e}")))?;
            } else if !dir.is_dir() {
                return Err(err(
                    "no store here: the directory does not exist (check --store; `tandem train` creates a store)"
                        .into(),
                ));
            }
            Arc::new(LocalFileSystem::new_with_prefix(&dir).map_err(|e| err(e.to_string()))?)
        };
        Ok(PolicyStore {
            inner,
            url: location.to_string(),
        })
    }

    pub fn url(&self) -> &str {
        &self.url
    }

    fn obj_err(path: &Path) -> impl FnOnce(object_store::Error) -> StoreError + '_ {
        move |source| StoreError::Object {
            path: path.to_string(),
            source,
        }
    }

    /// Stores bytes under their hash; storing the same content twice is fine.
    ///
    /// An object already under the name is read back and verified: a
    /// corrupt one (truncated, bit rot) is rewritten with these bytes,
    /// since the name proves what belongs there. So re-opening a job heals
    /// a damaged input blob instead of handing workers bytes they refuse.
    pub async fn put_blob(&self, bytes: &[u8]) -> Result<String, StoreError> {
        let hex = sha256_hex(bytes);
        let path = Path::from(format!("blobs/sha256/{hex}"));
        let opts = PutOptions {
            mode: PutMode::Create,
            ..Default::default()
        };
        match self
            .inner
            .put_opts(&path, PutPayload::from(Bytes::copy_from_slice(bytes)), opts)
            .await
        {
            Ok(_) => Ok(hex),
            Err(object_store::Error::AlreadyExists { .. }) => {
                match self.get_blob_sized(&hex, Some(bytes.len() as u64)).await {
                    Ok(_) => Ok(hex),
                    Err(StoreError::Corrupt { .. } | StoreError::WrongSize { .. }) => {
                        self.replace(path.as_ref(), bytes.to_vec()).await?;
                        Ok(hex)
                    }
                    Err(e) => Err(e),
                }
            }
            Err(e) => Err(Self::obj_err(&path)(e)),
        }
    }

    /// Reads a blob and verifies its hash; one over [`MAX_BLOB_BYTES`] is
    /// refused before it is read.
    pub async fn get_blob(&self, hex: &str) -> Result<Vec<u8>, StoreError> {
        self.get_blob_sized(hex, None).await
    }

    /// Reads a blob of `size` bytes (as its manifest records; `None`: not
    /// recorded, at most [`MAX_BLOB_BYTES`]) and verifies its hash. Any
    /// other size is refused before the object is read.
    pub async fn get_blob_sized(&self, hex: &str, size: Option<u64>) -> Result<Vec<u8>, StoreError> {
        let path = Path::from(format!("blobs/sha256/{hex}"));
        let bytes = self
            .get_limited(&path, size.map_or(Limit::AtMost(MAX_BLOB_BYTES), Limit::Exactly))
            .await?;
        let found = sha256_hex(&bytes);
        if found != hex {
            return Err(StoreError::Corrupt {
                path: path.to_string(),
                found,
            });
        }
        Ok(bytes.to_vec())
    }

    fn manifest_path(job: &str, version: u64) -> Path {
        Path::from(format!("jobs/{job}/manifest/{version:020}.json"))
    }

    /// Reads the object at `path` within `limit`, checked on its listed
    /// size before the body is read and on the bytes received after.
    async fn get_limited(&self, path: &Path, limit: Limit) -> Result<Bytes, StoreError> {
        let r = self.inner.get(path).await.map_err(Self::obj_err(path))?;
        limit.check(path, r.meta.size)?;
        let bytes = r.bytes().await.map_err(Self::obj_err(path))?;
        limit.check(path, bytes.len() as u64)?;
        Ok(bytes)
    }

    /// Commits `m` as version `m.version` (must not exist yet).
    pub async fn commit(&self, m: &Manifest) -> Result<(), StoreError> {
        check_job(&m.job)?;
        let path = Self::manifest_path(&m.job, m.version);
        let body = serde_json::to_vec_pretty(m).map_err(|e| StoreError::BadManifest {
            path: path.to_string(),
            msg: e.to_string(),
        })?;
        let opts = PutOptions {
            mode: PutMode::Create,
            ..Default::default()
        };
        match self.inner.put_opts(&path, PutPayload::from(body), opts).await {
            // The pointer is only a hint for `latest` (see there): a failed
            // write costs a later listing, never correctness, so it does
            // not fail the commit that already happened.
            Ok(_) => {
                let _ = self
                    .replace(
                        Self::pointer_path(&m.job).as_ref(),
                        m.version.to_string().into_bytes(),
                    )
                    .await;
                Ok(())
            }
            Err(object_store::Error::AlreadyExists { .. }) => Err(StoreError::Conflict {
                job: m.job.clone(),
                version: m.version,
            }),
            Err(e) => Err(Self::obj_err(&path)(e)),
        }
    }

    /// Manifest versions of a job, ascending.
    pub async fn versions(&self, job: &str) -> Result<Vec<u64>, StoreError> {
        check_job(job)?;
        self.numbered(&format!("jobs/{job}/manifest")).await
    }

    /// The numbers `n` of the `<n>.json` objects directly under `prefix`,
    /// ascending (manifest versions, job-lease generations).
    pub(crate) async fn numbered(&self, prefix: &str) -> Result<Vec<u64>, StoreError> {
        let mut out: Vec<u64> = self
            .list_names(prefix)
            .await?
            .iter()
            .filter_map(|n| n.strip_suffix(".json")?.parse().ok())
            .collect();
        out.sort_unstable();
        Ok(out)
    }

    /// A given manifest version, validated.
    pub async fn manifest(&self, job: &str, version: u64) -> Result<Manifest, StoreError> {
        check_job(job)?;
        let path = Self::manifest_path(job, version);
        let bytes = self
            .get_optional(path.as_ref(), MAX_MANIFEST_BYTES)
            .await?
            .ok_or_else(|| StoreError::NoVersion {
                job: job.to_string(),
                version,
            })?;
        let bad = |msg: String| StoreError::BadManifest {
            path: path.to_string(),
            msg,
        };
        // The schema first: a newer build's manifest (fields this one does
        // not know) is intact, not damage to repair.
        #[derive(Deserialize)]
        struct Head {
            schema: u64,
        }
        let head: Head = serde_json::from_slice(&bytes).map_err(|e| bad(e.to_string()))?;
        if !(u64::from(MANIFEST_SCHEMA_MIN)..=u64::from(MANIFEST_SCHEMA)).contains(&head.schema) {
            return Err(StoreError::ManifestSchema {
                path: path.to_string(),
                schema: head.schema,
            });
        }
        let m: Manifest = serde_json::from_slice(&bytes).map_err(|e| bad(e.to_string()))?;
        // The object key is the commit point: a manifest that names another
        // job or version is not this one's (copied or relabelled).
        if m.job != job || m.version != version {
            return Err(bad(format!(
                "names job `{}` version {}, not job `{job}` version {version} as its name says",
                m.job, m.version
            )));
        }
        let hex_ok = |h: &str| h.len() == 64 && h.chars().all(|c| c.is_ascii_hexdigit());
        let blobs = [&m.config_blob, &m.roll_library_blob]
            .into_iter()
            .chain(m.steps.values())
            .chain(m.policy_blob.iter())
            .chain(m.in_progress.iter().flat_map(|p| p.checkpoints.iter()));
        for b in blobs {
            if !hex_ok(b) {
                return Err(bad(format!("blob name `{b}` is not a sha256 hex digest")));
            }
        }
        Ok(m)
    }

    /// The newest manifest of a job, if any.
    ///
    /// Starts from the job's `latest` pointer and probes forward, so the
    /// cost does not grow with the job's history (checkpoints add a
    /// manifest every few seconds: listing 10,000 of them on S3 is ten
    /// list pages). The pointer is a hint written after each commit: a
    /// stale one costs a probe per missed version, and a missing or
    /// unusable one (older stores, a crash between commit and pointer)
    /// falls back to listing. The manifest names stay the commit points.
    ///
    /// The newest manifest must continue its predecessor ([`lineage_break`]):
    /// one that names other inputs, drops a step or changes the digest is
    /// not this job's commit (another job's manifest relabelled), an error.
    pub async fn latest(&self, job: &str) -> Result<Option<Manifest>, StoreError> {
        let Some(m) = self.newest(job).await? else {
            return Ok(None);
        };
        self.check_lineage(job, &m).await?;
        Ok(Some(m))
    }

    /// `m` (version `v` of `job`) against version `v - 1`, when that one
    /// reads back (a damaged or absent predecessor is history, not this).
    async fn check_lineage(&self, job: &str, m: &Manifest) -> Result<(), StoreError> {
        if m.version <= 1 {
            return Ok(());
        }
        let prev = match self.manifest(job, m.version - 1).await {
            Ok(p) => p,
            Err(e) if e.is_damaged_manifest() || matches!(e, StoreError::NoVersion { .. }) => return Ok(()),
            Err(e) => return Err(e),
        };
        match lineage_break(&prev, m) {
            None => Ok(()),
            Some(msg) => Err(StoreError::BadManifest {
                path: Self::manifest_path(job, m.version).to_string(),
                msg,
            }),
        }
    }

    /// The newest manifest that is intact, and the damaged ones above it
    /// ([`StoreError::is_damaged_manifest`]: truncated, not JSON, naming
    /// another job, version or inputs): what a resume continues from. Any
    /// other error (an unreachable store, a newer schema) is returned.
    pub async fn latest_intact(&self, job: &str) -> Result<Latest, StoreError> {
        match self.latest(job).await {
            Ok(manifest) => {
                return Ok(Latest {
                    manifest,
                    damaged: Vec::new(),
                })
            }
            Err(e) if e.is_damaged_manifest() => {}
            Err(e) => return Err(e),
        }
        let mut damaged = Vec::new();
        for &v in self.versions(job).await?.iter().rev() {
            let read = match self.manifest(job, v).await {
                Ok(m) => self.check_lineage(job, &m).await.map(|()| m),
                Err(e) => Err(e),
            };
            match read {
                Ok(m) => {
                    return Ok(Latest {
                        manifest: Some(m),
                        damaged,
                    })
                }
                Err(e) if e.is_damaged_manifest() => damaged.push((v, e)),
                Err(e) => return Err(e),
            }
        }
        Ok(Latest {
            manifest: None,
            damaged,
        })
    }

    /// Moves damaged manifest `version` of `job` out of its commit log to
    /// `jobs/<job>/damaged/<version>.json` (kept, not deleted; an earlier
    /// one of the same number is kept too, as `<version>-<n>.json`), so that the log
    /// reads as the intact history again and the next commit takes its
    /// number. Only the holder of the job lease may call it. Returns where
    /// it now is.
    pub async fn set_aside(&self, job: &str, version: u64) -> Result<String, StoreError> {
        check_job(job)?;
        let from = Self::manifest_path(job, version);
        for n in 0..1000u32 {
            let suffix = if n == 0 { String::new() } else { format!("-{n}") };
            let to = Path::from(format!("jobs/{job}/damaged/{version:020}{suffix}.json"));
            match self.inner.copy_if_not_exists(&from, &to).await {
                Ok(()) => {
                    self.remove(from.as_ref()).await?;
                    return Ok(to.to_string());
                }
                Err(object_store::Error::AlreadyExists { .. }) => continue,
                // S3 without a configured conditional copy: look, then copy
                // (only the lease holder writes here).
                Err(
                    object_store::Error::NotImplemented { .. } | object_store::Error::NotSupported { .. },
                ) => {
                    match self.inner.head(&to).await {
                        Ok(_) => continue,
                        Err(object_store::Error::NotFound { .. }) => {}
                        Err(e) => return Err(Self::obj_err(&to)(e)),
                    }
                    self.inner.copy(&from, &to).await.map_err(Self::obj_err(&from))?;
                    self.remove(from.as_ref()).await?;
                    return Ok(to.to_string());
                }
                Err(e) => return Err(Self::obj_err(&from)(e)),
            }
        }
        Err(StoreError::BadManifest {
            path: from.to_string(),
            msg: format!(
                "cannot set it aside: jobs/{job}/damaged/ already holds 1000 copies of this version"
            ),
        })
    }

    /// The newest manifest by the pointer (see [`latest`](Self::latest)),
    /// read back without its lineage check.
    async fn newest(&self, job: &str) -> Result<Option<Manifest>, StoreError> {
        check_job(job)?;
        if let Some(mut v) = self.pointer(job).await {
            match self.manifest(job, v).await {
                Ok(mut m) => loop {
                    match self.manifest(job, v + 1).await {
                        Ok(next) => (v, m) = (v + 1, next),
                        Err(StoreError::NoVersion { .. }) => return Ok(Some(m)),
                        Err(e) => return Err(e),
                    }
                },
                // Ahead of the log (damaged): list instead.
                Err(StoreError::NoVersion { .. }) => {}
                Err(e) => return Err(e),
            }
        }
        self.latest_by_listing(job).await
    }

    /// [`latest`](Self::latest) by listing every manifest (no pointer).
    pub async fn latest_by_listing(&self, job: &str) -> Result<Option<Manifest>, StoreError> {
        match self.versions(job).await?.last() {
            Some(&v) => Ok(Some(self.manifest(job, v).await?)),
            None => Ok(None),
        }
    }

    fn pointer_path(job: &str) -> Path {
        Path::from(format!("jobs/{job}/latest"))
    }

    /// The version the job's pointer names; `None` if absent or unreadable.
    async fn pointer(&self, job: &str) -> Option<u64> {
        let bytes = self
            .get_limited(&Self::pointer_path(job), Limit::AtMost(MAX_SMALL_OBJECT_BYTES))
            .await
            .ok()?;
        std::str::from_utf8(&bytes).ok()?.trim().parse().ok()
    }

    /// Reads an object that may be absent (manifests, job leases), of at
    /// most `limit` bytes.
    pub(crate) async fn get_optional(&self, path: &str, limit: u64) -> Result<Option<Bytes>, StoreError> {
        let p = Path::from(path);
        match self.get_limited(&p, Limit::AtMost(limit)).await {
            Ok(b) => Ok(Some(b)),
            Err(StoreError::Object {
                source: object_store::Error::NotFound { .. },
                ..
            }) => Ok(None),
            Err(e) => Err(e),
        }
    }

    /// Creates an object that must not exist yet; `false` if it did.
    pub(crate) async fn create(&self, path: &str, bytes: Vec<u8>) -> Result<bool, StoreError> {
        let p = Path::from(path);
        let opts = PutOptions {
            mode: PutMode::Create,
            ..Default::default()
        };
        match self.inner.put_opts(&p, PutPayload::from(bytes), opts).await {
            Ok(_) => Ok(true),
            Err(object_store::Error::AlreadyExists { .. }) => Ok(false),
            Err(e) => Err(Self::obj_err(&p)(e)),
        }
    }

    /// Writes an object, replacing it if present.
    pub(crate) async fn replace(&self, path: &str, bytes: Vec<u8>) -> Result<(), StoreError> {
        let p = Path::from(path);
        self.inner
            .put(&p, PutPayload::from(bytes))
            .await
            .map_err(Self::obj_err(&p))?;
        Ok(())
    }

    /// Deletes an object; an absent one is fine.
    pub(crate) async fn remove(&self, path: &str) -> Result<(), StoreError> {
        let p = Path::from(path);
        match self.inner.delete(&p).await {
            Ok(()) | Err(object_store::Error::NotFound { .. }) => Ok(()),
            Err(e) => Err(Self::obj_err(&p)(e)),
        }
    }

    /// File names directly under `prefix`.
    pub(crate) async fn list_names(&self, prefix: &str) -> Result<Vec<String>, StoreError> {
        let p = Path::from(prefix);
        let listed = self
            .inner
            .list_with_delimiter(Some(&p))
            .await
            .map_err(Self::obj_err(&p))?;
        Ok(listed
            .objects
            .iter()
            .filter_map(|o| o.location.filename().map(String::from))
            .collect())
    }

    /// Job names with at least one manifest.
    pub async fn jobs(&self) -> Result<Vec<String>, StoreError> {
        let prefix = Path::from("jobs");
        let listed = self
            .inner
            .list_with_delimiter(Some(&prefix))
            .await
            .map_err(Self::obj_err(&prefix))?;
        let mut out: Vec<String> = listed
            .common_prefixes
            .iter()
            .filter_map(|p| p.filename().map(String::from))
            .collect();
        out.sort();
        Ok(out)
    }

    /// Writes raw bytes at a path (tests use this to corrupt objects).
    #[doc(hidden)]
    pub async fn overwrite_raw(&self, path: &str, bytes: Vec<u8>) -> Result<(), StoreError> {
        self.replace(path, bytes).await
    }
}

/// What size an object read may have.
#[derive(Debug, Clone, Copy)]
enum Limit {
    /// Recorded by its manifest: anything else is damage.
    Exactly(u64),
    /// Not recorded: at most this.
    AtMost(u64),
}

impl Limit {
    fn check(self, path: &Path, found: u64) -> Result<(), StoreError> {
        match self {
            Limit::Exactly(expected) if found != expected => Err(StoreError::WrongSize {
                path: path.to_string(),
                found,
                expected,
            }),
            Limit::AtMost(limit) if found > limit => Err(StoreError::TooLarge {
                path: path.to_string(),
                found,
                limit,
            }),
            _ => Ok(()),
        }
    }
}

/// A one-thread runtime for the store's async API in unit tests.
#[cfg(test)]
pub(crate) fn test_runtime() -> tokio::runtime::Runtime {
    tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap()
}

#[cfg(test)]
mod tests {
    use super::test_runtime as rt;
    use super::*;

    fn manifest(version: u64) -> Manifest {
        Manifest {
            schema: MANIFEST_SCHEMA,
            job: "j1".into(),
            version,
            kind: JobKind::Coordinated,
            config_blob: sha256_hex(b"c"),
            roll_library_blob: sha256_hex(b"r"),
            roll_library_hash: "x".into(),
            steps: BTreeMap::new(),
            policy_blob: None,
            policy_digest: None,
            in_progress: None,
            sizes: BTreeMap::new(),
        }
    }

    #[test]
    fn blobs_roundtrip_and_corruption_is_detected() {
        let dir = tempfile::tempdir().unwrap();
        let s = PolicyStore::open(dir.path().to_str().unwrap()).unwrap();
        rt().block_on(async {
            let h = s.put_blob(b"hello").await.unwrap();
            assert_eq!(s.put_blob(b"hello").await.unwrap(), h);
            assert_eq!(s.get_blob(&h).await.unwrap(), b"hello");
            s.overwrite_raw(&format!("blobs/sha256/{h}"), b"hellO".to_vec())
                .await
                .unwrap();
            let e = s.get_blob(&h).await.unwrap_err().to_string();
            assert!(e.contains(&h) && e.contains("corrupt"), "{e}");
        });
    }

    #[test]
    fn storing_a_blob_again_repairs_a_corrupt_copy() {
        let s = PolicyStore::open("memory://").unwrap();
        rt().block_on(async {
            let h = s.put_blob(b"roll library").await.unwrap();
            let path = format!("blobs/sha256/{h}");
            s.overwrite_raw(&path, b"roll lib".to_vec()).await.unwrap();
            assert!(matches!(s.get_blob(&h).await, Err(StoreError::Corrupt { .. })));
            assert_eq!(s.put_blob(b"roll library").await.unwrap(), h);
            assert_eq!(s.get_blob(&h).await.unwrap(), b"roll library");
        });
    }

    #[test]
    fn latest_follows_the_pointer_and_survives_a_bad_one() {
        let s = PolicyStore::open("memory://").unwrap();
        rt().block_on(async {
            for v in 1..=5 {
                s.commit(&manifest(v)).await.unwrap();
            }
            assert_eq!(s.pointer("j1").await, Some(5));
            // Stale (a crash between commit and pointer): probes forward.
            s.overwrite_raw("jobs/j1/latest", b"2".to_vec()).await.unwrap();
            assert_eq!(s.latest("j1").await.unwrap().unwrap().version, 5);
            // Ahead of the log, garbage, or absent (older stores): lists.
            for bad in [&b"9"[..], b"x", b""] {
                s.overwrite_raw("jobs/j1/latest", bad.to_vec()).await.unwrap();
                assert_eq!(s.latest("j1").await.unwrap().unwrap().version, 5);
            }
            s.remove("jobs/j1/latest").await.unwrap();
            assert_eq!(s.latest("j1").await.unwrap().unwrap().version, 5);
            assert_eq!(s.latest_by_listing("j1").await.unwrap().unwrap().version, 5);
            // The pointer is not a manifest version.
            assert_eq!(s.versions("j1").await.unwrap(), vec![1, 2, 3, 4, 5]);
        });
    }

    #[test]
    fn manifests_commit_once_and_list() {
        let s = PolicyStore::open("memory://").unwrap();
        rt().block_on(async {
            assert!(s.latest("j1").await.unwrap().is_none());
            s.commit(&manifest(1)).await.unwrap();
            s.commit(&manifest(2)).await.unwrap();
            assert!(matches!(
                s.commit(&manifest(2)).await,
                Err(StoreError::Conflict { .. })
            ));
            assert_eq!(s.versions("j1").await.unwrap(), vec![1, 2]);
            assert_eq!(s.latest("j1").await.unwrap().unwrap().version, 2);
            assert_eq!(s.jobs().await.unwrap(), vec!["j1".to_string()]);
            s.overwrite_raw(
                "jobs/j1/manifest/00000000000000000003.json",
                b"{not json".to_vec(),
            )
            .await
            .unwrap();
            let e = s.latest("j1").await.unwrap_err().to_string();
            assert!(e.contains("00000000000000000003.json"), "{e}");
            assert!(matches!(s.versions("../x").await, Err(StoreError::BadJobName(_))));
        });
    }

    #[test]
    fn old_schemas_read_as_coordinated_and_kind_roundtrips() {
        let s = PolicyStore::open("memory://").unwrap();
        let hex = sha256_hex(b"c");
        rt().block_on(async {
            for schema in [1, 2] {
                // Written by an older build: no `kind` field.
                let old = format!(
                    r#"{{"schema": {schema}, "job": "old", "version": {schema}, "config_blob": "{hex}",
                        "roll_library_blob": "{hex}", "roll_library_hash": "x", "steps": {{}},
                        "policy_blob": null, "policy_digest": null}}"#
                );
                s.overwrite_raw(&format!("jobs/old/manifest/{schema:020}.json"), old.into_bytes())
                    .await
                    .unwrap();
                let m = s.manifest("old", schema).await.unwrap();
                assert_eq!(m.kind, JobKind::Coordinated, "schema {schema}");
            }
            let mut m = manifest(1);
            m.kind = JobKind::Uncoordinated;
            s.commit(&m).await.unwrap();
            assert_eq!(
                s.latest("j1").await.unwrap().unwrap().kind,
                JobKind::Uncoordinated
            );
            let text = serde_json::to_string(&m).unwrap();
            assert!(text.contains(r#""kind":"uncoordinated""#), "{text}");
            let bad = text
                .replace("uncoordinated", "sideways")
                .replace(r#""version":1"#, r#""version":2"#);
            s.overwrite_raw("jobs/j1/manifest/00000000000000000002.json", bad.into_bytes())
                .await
                .unwrap();
            let e = s.manifest("j1", 2).await.unwrap_err().to_string();
            assert!(
                e.contains("00000000000000000002.json") && e.contains("sideways"),
                "{e}"
            );
        });
    }

    /// A manifest of job `j1` with inputs of its own, one committed step
    /// per version, the last one complete.
    fn history(s: &PolicyStore, versions: u64) -> Vec<Manifest> {
        let mut out = Vec::new();
        let mut m = manifest(0);
        for v in 1..=versions {
            m.version = v;
            m.steps
                .insert((versions - v) as usize, sha256_hex(&v.to_le_bytes()));
            if v == versions {
                m.policy_blob = Some(sha256_hex(b"policy"));
                m.policy_digest = Some("d".into());
            }
            rt().block_on(s.commit(&m)).unwrap();
            out.push(m.clone());
        }
        out
    }

    fn mpath(job: &str, v: u64) -> String {
        format!("jobs/{job}/manifest/{v:020}.json")
    }

    /// Issue 29: the newest manifest cut at any length is damage that
    /// names the object; a resume continues from the newest intact one,
    /// and commits above the damaged one.
    #[test]
    fn a_truncated_newest_manifest_falls_back_to_the_newest_intact_one() {
        let s = PolicyStore::open("memory://").unwrap();
        let ms = history(&s, 3);
        let full = serde_json::to_vec_pretty(&ms[2]).unwrap();
        rt().block_on(async {
            for cut in [0, 1, full.len() / 3, full.len() / 2, full.len() - 2] {
                s.overwrite_raw(&mpath("j1", 3), full[..cut].to_vec())
                    .await
                    .unwrap();
                let e = s.latest("j1").await.unwrap_err();
                assert!(e.is_damaged_manifest(), "cut {cut}: {e}");
                assert!(e.to_string().contains(&mpath("j1", 3)), "{e}");
                let l = s.latest_intact("j1").await.unwrap();
                assert_eq!(l.manifest.as_ref(), Some(&ms[1]), "cut {cut}");
                assert_eq!(l.damaged.len(), 1);
                assert_eq!(l.damaged[0].0, 3);
                assert_eq!(l.top_version(), 3);
            }
            // Set aside (a resume's repair), the log is intact again.
            let aside = s.set_aside("j1", 3).await.unwrap();
            assert_eq!(aside, "jobs/j1/damaged/00000000000000000003.json");
            assert!(s
                .get_optional(&aside, MAX_MANIFEST_BYTES)
                .await
                .unwrap()
                .is_some());
            assert_eq!(s.latest("j1").await.unwrap().as_ref(), Some(&ms[1]));
            assert_eq!(s.versions("j1").await.unwrap(), vec![1, 2]);
            s.overwrite_raw(&mpath("j1", 3), full[..3].to_vec())
                .await
                .unwrap();
            // Every manifest damaged: nothing to continue, versions taken.
            for v in 1..=2 {
                s.overwrite_raw(&mpath("j1", v), b"{".to_vec()).await.unwrap();
            }
            let l = s.latest_intact("j1").await.unwrap();
            assert!(l.manifest.is_none());
            assert_eq!(l.top_version(), 3);
        });
        // An intact job has nothing damaged.
        let t = PolicyStore::open("memory://").unwrap();
        let ms = history(&t, 2);
        rt().block_on(async {
            let l = t.latest_intact("j1").await.unwrap();
            assert_eq!(l.manifest.as_ref(), Some(&ms[1]));
            assert!(l.damaged.is_empty());
        });
    }

    /// Issue 29: another job's manifest put at this job's next version is
    /// refused whether copied as is (its job and version contradict the
    /// object key) or relabelled (it breaks the job's history: other
    /// inputs, a step dropped or renamed, another digest).
    #[test]
    fn another_jobs_manifest_relabelled_as_this_ones_is_refused() {
        let s = PolicyStore::open("memory://").unwrap();
        let ms = history(&s, 2);
        let mut other = ms[1].clone();
        other.job = "j2".into();
        other.version = 7;
        other.config_blob = sha256_hex(b"other config");
        let relabel = |m: &Manifest| {
            let mut m = m.clone();
            m.job = "j1".into();
            m.version = 3;
            m
        };
        let mut cases: Vec<(&str, Manifest, &str)> = vec![
            ("copied", other.clone(), "names job `j2` version 7"),
            ("relabelled", relabel(&other), "config blob"),
        ];
        let mut m = relabel(&ms[1]);
        m.roll_library_blob = sha256_hex(b"other library");
        cases.push(("other roll library", m, "roll library blob"));
        let mut m = relabel(&ms[1]);
        m.kind = JobKind::Uncoordinated;
        cases.push(("other kind", m, "kind"));
        let mut m = relabel(&ms[1]);
        m.steps.remove(&0);
        cases.push(("a step dropped", m, "step 0"));
        let mut m = relabel(&ms[1]);
        m.steps.insert(1, sha256_hex(b"another step"));
        cases.push(("a step renamed", m, "step 1"));
        let mut m = relabel(&ms[1]);
        m.policy_digest = Some("e".into());
        cases.push(("another digest", m, "policy digest"));
        rt().block_on(async {
            for (what, m, says) in cases {
                let body = serde_json::to_vec_pretty(&m).unwrap();
                s.overwrite_raw(&mpath("j1", 3), body).await.unwrap();
                s.overwrite_raw("jobs/j1/latest", b"3".to_vec()).await.unwrap();
                let e = s.latest("j1").await.unwrap_err();
                assert!(e.is_damaged_manifest(), "{what}: {e}");
                let text = e.to_string();
                assert!(
                    text.contains(&mpath("j1", 3)) && text.contains(says),
                    "{what}: {text}"
                );
                let l = s.latest_intact("j1").await.unwrap();
                assert_eq!(l.manifest.as_ref(), Some(&ms[1]), "{what}");
                assert_eq!(l.top_version(), 3, "{what}");
            }
            // The same manifest committed again (a repair) continues it.
            s.remove(&mpath("j1", 3)).await.unwrap();
            s.commit(&relabel(&ms[1])).await.unwrap();
            assert_eq!(s.latest("j1").await.unwrap().unwrap().version, 3);
        });
    }

    /// A manifest of a newer schema is not damage: refused by name, never
    /// skipped over by a resume.
    #[test]
    fn a_newer_schema_is_refused_not_repaired() {
        let s = PolicyStore::open("memory://").unwrap();
        history(&s, 1);
        rt().block_on(async {
            let body = format!(
                r#"{{"schema": {}, "job": "j1", "version": 2, "new": 1}}"#,
                MANIFEST_SCHEMA + 1
            );
            s.overwrite_raw(&mpath("j1", 2), body.into_bytes()).await.unwrap();
            let e = s.latest("j1").await.unwrap_err();
            assert!(matches!(e, StoreError::ManifestSchema { .. }), "{e}");
            assert!(!e.is_damaged_manifest());
            assert!(e.to_string().contains("newer"), "{e}");
            assert!(s.latest_intact("j1").await.is_err());
        });
    }

    /// Issue 29: reads are size-checked before the body is read: a blob by
    /// the size its manifest records (any other is damage, repaired by
    /// storing the content again), a manifest and an unrecorded blob under
    /// a cap.
    #[test]
    fn reads_are_size_checked() {
        let s = PolicyStore::open("memory://").unwrap();
        history(&s, 1);
        rt().block_on(async {
            let h = s.put_blob(b"a step").await.unwrap();
            assert_eq!(s.get_blob_sized(&h, Some(6)).await.unwrap(), b"a step");
            let path = format!("blobs/sha256/{h}");
            for bad in [&b""[..], b"a ste", b"a step and more"] {
                s.overwrite_raw(&path, bad.to_vec()).await.unwrap();
                let e = s.get_blob_sized(&h, Some(6)).await.unwrap_err();
                assert!(matches!(e, StoreError::WrongSize { .. }) && e.is_damage(), "{e}");
                assert!(e.to_string().contains(&path), "{e}");
                assert_eq!(s.put_blob(b"a step").await.unwrap(), h);
                assert_eq!(s.get_blob_sized(&h, Some(6)).await.unwrap(), b"a step");
            }
            let big = vec![b' '; MAX_MANIFEST_BYTES as usize + 1];
            s.overwrite_raw(&mpath("j1", 2), big).await.unwrap();
            let e = s.manifest("j1", 2).await.unwrap_err();
            assert!(
                matches!(e, StoreError::TooLarge { .. }) && e.is_damaged_manifest(),
                "{e}"
            );
            assert_eq!(s.latest_intact("j1").await.unwrap().manifest.unwrap().version, 1);
        });
    }
}
