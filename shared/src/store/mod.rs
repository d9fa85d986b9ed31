//! The policy store on object storage (object_store crate).
//!
//! Layout (the distributed issue extends it, never breaks it):
//!
//! ```text
//! blobs/sha256/<hex>                      immutable, content-addressed
//! jobs/<job>/manifest/<20-digit n>.json   commit log; written with
//!                                         PutMode::Create: the name is the
//!                                         commit point, a lost race re-reads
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
/// 3 added `kind`; older manifests are coordinated jobs).
pub const MANIFEST_SCHEMA: u32 = 3;
/// Oldest manifest schema this build still reads.
pub const MANIFEST_SCHEMA_MIN: u32 = 1;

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
    #[error("object {path} is not a valid manifest: {msg}")]
    BadManifest { path: String, msg: String },
    #[error("job name `{0}` is invalid: use letters, digits, '-', '_' or '.', not starting with '.'")]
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
                | StoreError::Object {
                    source: object_store::Error::NotFound { .. },
                    ..
                }
        )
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

fn check_job(job: &str) -> Result<(), StoreError> {
    let ok = !job.is_empty()
        && job.len() <= 128
        && !job.starts_with('.')
        && job
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || matches!(c, '-' | '_' | '.'));
    if ok {
        Ok(())
    } else {
        Err(StoreError::BadJobName(job.to_string()))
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
            Err(object_store::Error::AlreadyExists { .. }) => match self.get_blob(&hex).await {
                Ok(_) => Ok(hex),
                Err(StoreError::Corrupt { .. }) => {
                    self.replace(path.as_ref(), bytes.to_vec()).await?;
                    Ok(hex)
                }
                Err(e) => Err(e),
            },
            Err(e) => Err(Self::obj_err(&path)(e)),
        }
    }

    /// Reads a blob and verifies its hash.
    pub async fn get_blob(&self, hex: &str) -> Result<Vec<u8>, StoreError> {
        let path = Path::from(format!("blobs/sha256/{hex}"));
        let bytes = self
            .inner
            .get(&path)
            .await
            .map_err(Self::obj_err(&path))?
            .bytes()
            .await
            .map_err(Self::obj_err(&path))?;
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
            .get_optional(path.as_ref())
            .await?
            .ok_or_else(|| StoreError::NoVersion {
                job: job.to_string(),
                version,
            })?;
        let bad = |msg: String| StoreError::BadManifest {
            path: path.to_string(),
            msg,
        };
        let m: Manifest = serde_json::from_slice(&bytes).map_err(|e| bad(e.to_string()))?;
        if !(MANIFEST_SCHEMA_MIN..=MANIFEST_SCHEMA).contains(&m.schema) {
            return Err(bad(format!(
                "schema {} (this build reads {MANIFEST_SCHEMA_MIN}..={MANIFEST_SCHEMA})",
                m.schema
            )));
        }
        if m.job != job || m.version != version {
            return Err(bad(format!("names job `{}` version {}", m.job, m.version)));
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
    pub async fn latest(&self, job: &str) -> Result<Option<Manifest>, StoreError> {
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
            .inner
            .get(&Self::pointer_path(job))
            .await
            .ok()?
            .bytes()
            .await
            .ok()?;
        std::str::from_utf8(&bytes).ok()?.trim().parse().ok()
    }

    /// Reads an object that may be absent (job leases).
    pub(crate) async fn get_optional(&self, path: &str) -> Result<Option<Bytes>, StoreError> {
        let p = Path::from(path);
        match self.inner.get(&p).await {
            Ok(r) => Ok(Some(r.bytes().await.map_err(Self::obj_err(&p))?)),
            Err(object_store::Error::NotFound { .. }) => Ok(None),
            Err(e) => Err(Self::obj_err(&p)(e)),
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
}
