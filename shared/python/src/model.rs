//! What a closed-loop run needs besides a policy: the job's config, its
//! roll library and the transition kernel built from them; where they
//! come from (a config file or preset, or a job in a local store), and the
//! checks that they are the ones a policy was trained on.

use crate::error::{Error, Result};
use std::future::Future;
use std::path::Path;
use std::sync::Arc;
use std::task::{Context, Poll, Wake, Waker};
use tandem::rmc::policy::{config_hash, PolicyData, Provenance};
use tandem::store::{JobKind, Manifest, PolicyStore};
use tandem::uncoordinated::UncoordinatedPolicy;
use tandem::{Config, RollLibrary, TransitionKernel};

/// A job's model: config (as the job stores it), roll library, kernel.
pub struct Model {
    pub config: Config,
    pub library: RollLibrary,
    pub kernel: TransitionKernel,
    /// The local store the model was read from (its uncoordinated
    /// baselines can be flown beside it).
    pub store: Option<String>,
}

/// The config of `config=` (a TOML file) or `preset=`; the default preset
/// when neither, as on the command line.
pub fn resolve_config(config: Option<&Path>, preset: Option<&str>) -> Result<Config> {
    match (config, preset) {
        (Some(_), Some(_)) => Err(Error::value("config, preset: give one of them, not both")),
        (Some(path), None) => Ok(Config::from_file(path)?),
        (None, Some(name)) => Ok(Config::preset(name).map_err(|e| Error::value(format!("preset: {e}")))?),
        (None, None) => Ok(Config::preset(tandem::model::config::DEFAULT_PRESET)?),
    }
}

impl Model {
    /// The model of a config given by the user: its roll library built
    /// (synthesised, or imported from `roll_library.file`), the config
    /// named as a job stores it (an imported library by content hash).
    pub fn from_config(cfg: &Config) -> Result<Model> {
        let library = RollLibrary::for_config(cfg)?;
        let config = cfg.with_library_content(&library.content_hash());
        Ok(Model::new(config, library, None))
    }

    fn new(config: Config, library: RollLibrary, store: Option<String>) -> Model {
        let kernel = TransitionKernel::new(&config, &library);
        Model {
            config,
            library,
            kernel,
            store,
        }
    }

    /// Refuses a model other than the one `prov`'s policy was trained on:
    /// its decisions would be flown in dynamics it never saw.
    pub fn check_trained_on(&self, prov: &Provenance, what: &str) -> Result<()> {
        let h = config_hash(&self.config);
        if h != prov.config_hash {
            return Err(Error::value(format!(
                "{what}: config hash {h} is not the policy's ({}): give the config the policy was trained with (`tandem config show` of its job)",
                prov.config_hash
            )));
        }
        let l = self.library.content_hash();
        if l != prov.roll_library_hash {
            return Err(Error::value(format!(
                "{what}: roll library hash {l} is not the policy's ({})",
                prov.roll_library_hash
            )));
        }
        Ok(())
    }
}

/// Drives a future to completion on this thread. The local store's
/// object_store backend does its file I/O inline when no tokio runtime
/// is running, so no runtime (and no tokio dependency) is needed.
fn block_on<F: Future>(f: F) -> F::Output {
    struct Unpark(std::thread::Thread);
    impl Wake for Unpark {
        fn wake(self: Arc<Self>) {
            self.0.unpark();
        }
    }
    let waker = Waker::from(Arc::new(Unpark(std::thread::current())));
    let mut cx = Context::from_waker(&waker);
    let mut f = std::pin::pin!(f);
    loop {
        match f.as_mut().poll(&mut cx) {
            Poll::Ready(v) => return v,
            Poll::Pending => std::thread::park(),
        }
    }
}

fn store_err(e: tandem::store::StoreError) -> Error {
    Error::value(e.to_string())
}

/// Opens a local store (a directory or `file:///dir`). S3 needs an async
/// runtime this package does not carry: copy the job's policy out with
/// `tandem policy export` instead.
pub fn open_local_store(location: &str) -> Result<PolicyStore> {
    if location.contains("://") && !location.starts_with("file://") {
        return Err(Error::value(format!(
            "store = `{location}`: only local stores (a directory or file:///dir) are read from Python; use `tandem policy export` for a policy in another store"
        )));
    }
    let local = location.strip_prefix("file://").unwrap_or(location);
    if !Path::new(local).is_dir() {
        return Err(Error::NotFound(format!(
            "store = `{location}`: no store here (the directory does not exist)"
        )));
    }
    PolicyStore::open_existing(location).map_err(store_err)
}

/// The manifest of `JOB` or `JOB@VERSION`.
fn manifest(store: &PolicyStore, job_ref: &str) -> Result<Manifest> {
    let (job, version) = match job_ref.split_once('@') {
        None => (job_ref, None),
        Some((job, v)) => (
            job,
            Some(v.parse::<u64>().map_err(|_| {
                Error::value(format!(
                    "job = `{job_ref}`: the version after '@' must be a manifest number"
                ))
            })?),
        ),
    };
    block_on(async {
        match version {
            Some(v) => store.manifest(job, v).await.map_err(store_err),
            None => store
                .latest(job)
                .await
                .map_err(store_err)?
                .ok_or_else(|| Error::value(format!("job = `{job}`: not found in store {}", store.url()))),
        }
    })
}

/// The complete blob of a job of `kind`, verified against its manifest by
/// `digest` (as `tandem policy` does).
fn policy_blob(store: &PolicyStore, job_ref: &str, kind: JobKind) -> Result<(Manifest, Vec<u8>)> {
    let m = manifest(store, job_ref)?;
    if m.kind != kind {
        return Err(Error::value(format!(
            "job = `{}`: a {} job, not {kind}",
            m.job, m.kind
        )));
    }
    let Some(hex) = &m.policy_blob else {
        return Err(Error::value(format!(
            "job = `{}`: manifest {} is not complete ({} steps committed; resume its training)",
            m.job,
            m.version,
            m.steps.len()
        )));
    };
    let bytes = block_on(store.get_blob(hex)).map_err(store_err)?;
    Ok((m, bytes))
}

fn check_digest(m: &Manifest, digest: &str) -> Result<()> {
    if m.policy_digest.as_deref() != Some(digest) {
        return Err(Error::value(format!(
            "job = `{}`: policy content digest {digest} does not match the manifest's",
            m.job
        )));
    }
    Ok(())
}

/// A coordinated job's policy and model from a local store, verified.
pub fn load_job(location: &str, job_ref: &str) -> Result<(Manifest, PolicyData, Model)> {
    let store = open_local_store(location)?;
    let (m, bytes) = policy_blob(&store, job_ref, JobKind::Coordinated)?;
    let p = PolicyData::from_bytes(&bytes).map_err(|e| Error::value(format!("job = `{}`: {e}", m.job)))?;
    check_digest(&m, &p.digest())?;
    let lib_bytes = block_on(store.get_blob(&m.roll_library_blob)).map_err(store_err)?;
    let origin = format!("roll library blob {} of job `{}`", m.roll_library_blob, m.job);
    let lib = RollLibrary::from_csv_bytes(lib_bytes, &origin, &p.config)?;
    let model = Model::new(p.config.clone(), lib, Some(location.to_string()));
    model.check_trained_on(&p.provenance, &format!("job = `{}`", m.job))?;
    Ok((m, p, model))
}

/// Config fields of the model both policies must share to be compared
/// (as `tandem eval --uncoordinated` checks).
const MODEL_FIELDS: &[&str] = &["uav.", "roll_library.", "timing.ts", "target.", "sensor."];

/// An uncoordinated baseline job of the model's store, refused if its
/// model differs from `model`'s.
pub fn load_uncoordinated(model: &Model, job_ref: &str) -> Result<UncoordinatedPolicy> {
    let Some(location) = &model.store else {
        return Err(Error::value(
            "uncoordinated: the baseline job is read from the policy's store: load the policy with Policy.from_store",
        ));
    };
    let store = open_local_store(location)?;
    let (m, bytes) = policy_blob(&store, job_ref, JobKind::Uncoordinated)
        .map_err(|e| Error::value(format!("uncoordinated: {e}")))?;
    let p = UncoordinatedPolicy::from_bytes(&bytes)
        .map_err(|e| Error::value(format!("uncoordinated = `{}`: {e}", m.job)))?;
    check_digest(&m, &p.digest()).map_err(|e| Error::value(format!("uncoordinated: {e}")))?;
    let differ: Vec<String> = p
        .config
        .diff(&model.config)
        .into_iter()
        .filter(|d| MODEL_FIELDS.iter().any(|f| d.starts_with(f)))
        .collect();
    if !differ.is_empty() {
        return Err(Error::value(format!(
            "uncoordinated = `{}`: its model differs from the policy's ({})",
            m.job,
            differ.join("; ")
        )));
    }
    Ok(p)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn block_on_runs_a_future_that_waits() {
        // A future that is pending once and wakes itself: the park/unpark path.
        let mut polled = false;
        let f = std::future::poll_fn(|cx| {
            if polled {
                Poll::Ready(7)
            } else {
                polled = true;
                cx.waker().wake_by_ref();
                Poll::Pending
            }
        });
        assert_eq!(block_on(f), 7);
    }

    #[test]
    fn config_sources_are_exclusive_and_named() {
        assert!(resolve_config(None, None).is_ok());
        let e = resolve_config(Some(Path::new("x.toml")), Some("quick")).expect_err("both");
        assert!(e.message().starts_with("config, preset"), "{e}");
        let e = resolve_config(None, Some("huge")).expect_err("unknown");
        assert!(e.message().starts_with("preset: unknown preset `huge`"), "{e}");
        let e = resolve_config(Some(Path::new("/nonexistent/x.toml")), None).expect_err("missing");
        assert!(matches!(e, Error::NotFound(_)), "{e:?}");
    }

    #[test]
    fn only_local_stores() {
        let Err(e) = open_local_store("s3://bucket/x") else {
            panic!("s3 accepted")
        };
        assert!(e.message().contains("only local stores"), "{e}");
        let Err(e) = open_local_store("/nonexistent/store") else {
            panic!("missing store accepted")
        };
        assert!(matches!(e, Error::NotFound(_)), "{e:?}");
    }
}
