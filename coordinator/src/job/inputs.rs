//! A job's inputs, resolved, checked and named in one place: the config,
//! the roll library, and what the job takes from other jobs by content
//! ([`Dependency`]). [`open_job`](super::open_job) resolves them
//! ([`resolve_inputs`]) before it stores anything, so the stored config,
//! the digest, a resume and every worker see content, never a job name
//! that could be retrained under them. [`JobInputs`] is what workers are
//! told to fetch.

use super::stored::load_stored;
use anyhow::{bail, Context, Result};
use std::sync::Arc;
use std::time::Instant;
use tandem::decoupled::{DecoupledError, DecoupledValues};
use tandem::model::config::LIBRARY_CONTENT_PREFIX;
use tandem::store::{JobKind, PolicyStore};
use tandem::uncoordinated::{StepTables, UncoordinatedContext, UncoordinatedPolicy, ValueTable};
use tandem::{Config, RollLibrary};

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

/// A job's inputs resolved: what its context is built from.
#[derive(Clone)]
pub struct ResolvedInputs {
    /// The config, every [`Dependency`] named by content (`sha256:<blob>`);
    /// the roll library as given (see [`stored_config`](Self::stored_config)).
    pub config: Config,
    pub library: RollLibrary,
    /// What the job takes from other jobs, by content.
    pub dependencies: Dependencies,
}

impl ResolvedInputs {
    /// The config as the job's config blob holds it: an imported roll
    /// library named by content too, never by path.
    pub fn stored_config(&self) -> Config {
        self.config.with_library_content(&self.library.content_hash())
    }
}

/// What a job takes from other jobs, resolved to content: one field per
/// [`Dependency`], `None` where the config names none.
#[derive(Clone, Default)]
pub struct Dependencies {
    /// [`Dependency::DecoupledValues`]: the feature tables built from an
    /// uncoordinated job.
    pub decoupled: Option<Arc<DecoupledValues>>,
    /// [`Dependency::IterationBase`]: the base policy's tables (`pi_0` of
    /// an uncoordinated job).
    pub base: Option<Arc<DecoupledValues>>,
}

/// A kind of input one job takes from another: a config field names the
/// other job (`JOB[@VERSION]`), or, once resolved and as stored, the
/// content taken from it (`sha256:<blob>`). Another kind (policy
/// iteration: a job's policy as the next job's input) is one more
/// variant, its field in [`Dependencies`] and its arm in each method here.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Dependency {
    /// `regression.decoupled_values` (SPEC 6.1): the uncoordinated job a
    /// coordinated job takes its feature tables from.
    DecoupledValues,
    /// `iteration.base` (SPEC 7.2): the uncoordinated job whose decoupled
    /// policy a policy-iteration job's paths follow.
    IterationBase,
}

impl Dependency {
    pub const ALL: [Dependency; 2] = [Dependency::DecoupledValues, Dependency::IterationBase];

    /// The config field that names it (every error about it names it).
    pub fn field(self) -> &'static str {
        match self {
            Dependency::DecoupledValues => "regression.decoupled_values",
            Dependency::IterationBase => "iteration.base",
        }
    }

    /// What `cfg` names for it, if anything: a job or content.
    pub fn named_in(self, cfg: &Config) -> Option<&str> {
        match self {
            Dependency::DecoupledValues => cfg.regression.decoupled_values.as_deref(),
            Dependency::IterationBase => cfg.iteration.as_ref().map(|it| it.base.as_str()),
        }
    }

    /// Why a job of `kind` cannot take it (`None`: it can).
    fn refused_for(self, kind: JobKind) -> Option<&'static str> {
        match (self, kind) {
            (Dependency::DecoupledValues, JobKind::Coordinated) => None,
            (Dependency::DecoupledValues, JobKind::Uncoordinated) => Some(
                "only a coordinated job takes decoupled-value features (remove it for --baseline uncoordinated)",
            ),
            (Dependency::IterationBase, JobKind::Coordinated) => None,
            (Dependency::IterationBase, JobKind::Uncoordinated) => Some(
                "only a coordinated job iterates on a base policy (remove [iteration] for --baseline uncoordinated)",
            ),
        }
    }

    /// Resolves `name`, what `cfg` names for it, into `deps`; `cfg` then
    /// names it by content. Tables already resolved for another field
    /// under the same name (features and a base from one job) are reused:
    /// the same job and config give the same tables.
    async fn resolve(
        self,
        store: &PolicyStore,
        name: &str,
        cfg: &mut Config,
        deps: &mut Dependencies,
        resolved: &mut Vec<(String, (String, Arc<DecoupledValues>))>,
    ) -> Result<()> {
        let (content, d) = match resolved.iter().find(|(n, _)| n == name) {
            Some((_, tables)) => tables.clone(),
            None => {
                let tables = decoupled_values(store, cfg, name, self).await?;
                resolved.push((name.to_string(), tables.clone()));
                tables
            }
        };
        match self {
            Dependency::DecoupledValues => {
                cfg.regression.decoupled_values = Some(content);
                deps.decoupled = Some(d);
            }
            Dependency::IterationBase => {
                if let Some(it) = cfg.iteration.as_mut() {
                    it.base = content;
                }
                deps.base = Some(d);
            }
        }
        Ok(())
    }
}

/// The job's inputs resolved and checked: each [`Dependency`] the config
/// names is refused for a job of a kind that does not take it, else read
/// back (content) or built from the job it names (checked, stored as a
/// blob, and named by content in the returned config).
pub async fn resolve_inputs(
    store: &PolicyStore,
    cfg: &Config,
    lib: &RollLibrary,
    kind: JobKind,
) -> Result<ResolvedInputs> {
    let mut config = cfg.clone();
    let mut dependencies = Dependencies::default();
    let mut resolved = Vec::new();
    for d in Dependency::ALL {
        let Some(name) = d.named_in(&config).map(str::to_owned) else {
            continue;
        };
        if let Some(why) = d.refused_for(kind) {
            bail!("{}: {why}", d.field());
        }
        d.resolve(store, &name, &mut config, &mut dependencies, &mut resolved)
            .await?;
    }
    Ok(ResolvedInputs {
        config,
        library: lib.clone(),
        dependencies,
    })
}

/// The tables of `dep` (features or a base, both `Q_unc` of an
/// uncoordinated job) named `name` in `cfg`: content read back, or the
/// uncoordinated job it names checked (complete, same model, long enough
/// horizon) and turned into tables, stored as a blob. Returns the field's
/// value by content and the tables.
async fn decoupled_values(
    store: &PolicyStore,
    cfg: &Config,
    name: &str,
    dep: Dependency,
) -> Result<(String, Arc<DecoupledValues>)> {
    let field = dep.field();
    if let Some(hex) = name.strip_prefix(LIBRARY_CONTENT_PREFIX) {
        let bytes = store
            .get_blob(hex)
            .await
            .with_context(|| format!("{field} = {name}"))?;
        let d = DecoupledValues::from_bytes(&bytes).with_context(|| format!("{field} = {name}"))?;
        return Ok((name.to_string(), Arc::new(d)));
    }
    let what = format!("{field} = \"{name}\"");
    let (m, p) = load_stored::<UncoordinatedPolicy>(store, name)
        .await
        .with_context(|| what.clone())?;
    same_model(&what, &p.config, cfg, "this job's")?;
    let lib_bytes = store.get_blob(&m.roll_library_blob).await?;
    let origin = format!("roll library blob {} of job `{name}`", m.roll_library_blob);
    let lib = RollLibrary::from_csv_bytes(lib_bytes, &origin, &p.config)?;
    let steps = DecoupledValues::steps_for(cfg);
    let job_cfg = cfg.clone();
    // The build is CPU work, off the runtime; it reads the job's tables
    // one step at a time as it goes (two held at once), through the
    // runtime's handle.
    let rt = tokio::runtime::Handle::try_current().context("resolving the decoupled-value tables")?;
    let (job, blobs) = (name.to_string(), store.clone());
    let build = rt.spawn_blocking({
        let rt = rt.clone();
        move || -> Result<_> {
            let name = job;
            let ctx = UncoordinatedContext::new(&p.config, &lib)?;
            let t0 = Instant::now();
            // One build serves the features, the iteration base, or both.
            tracing::info!(
                "decoupled tables ({field}): Q_unc of job `{name}` (K = {}) for {steps} step(s) ...",
                ctx.horizon
            );
            let read = |t: usize, a: usize| -> Result<ValueTable> {
                if t == ctx.horizon {
                    return Ok(ctx.terminal(a)?);
                }
                let Some(index) = m.steps.get(&t) else {
                    bail!("job `{name}` has no committed step {t}");
                };
                let tables = StepTables::from_bytes(&rt.block_on(blobs.get_blob(index))?, t)?;
                let bytes = rt.block_on(blobs.get_blob(&tables.tables[a]))?;
                Ok(ctx.decode_table(&bytes, a, t)?)
            };
            let d = DecoupledValues::build_for(&job_cfg, &ctx, &p.digest(), |t, a| {
                read(t, a).map_err(|e| DecoupledError::Invalid(format!("{e:#}")))
            })
            .with_context(|| what)?;
            Ok((d.to_bytes()?, d, t0))
        }
    });
    let (bytes, d, t0) = build.await.context("building the decoupled-value tables")??;
    let hex = store.put_blob(&bytes).await?;
    tracing::info!(
        "decoupled-value tables: blob {hex} ({:.1} s)",
        t0.elapsed().as_secs_f64()
    );
    Ok((format!("{LIBRARY_CONTENT_PREFIX}{hex}"), Arc::new(d)))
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

#[cfg(test)]
mod tests {
    use super::*;

    fn config(decoupled: Option<&str>) -> (Config, RollLibrary) {
        let mut c = Config::preset("quick").unwrap();
        c.roll_library.trajectories = 10;
        c.regression.decoupled_values = decoupled.map(String::from);
        let lib = RollLibrary::for_config(&c).unwrap();
        (c, lib)
    }

    async fn resolve(decoupled: Option<&str>, kind: JobKind) -> Result<ResolvedInputs> {
        let store = PolicyStore::open("memory://").unwrap();
        let (c, lib) = config(decoupled);
        resolve_inputs(&store, &c, &lib, kind).await
    }

    #[tokio::test]
    async fn a_job_without_dependencies_keeps_its_config() {
        let (c, lib) = config(None);
        let r = resolve(None, JobKind::Coordinated).await.unwrap();
        assert_eq!(r.config, c);
        assert!(r.dependencies.decoupled.is_none());
        assert_eq!(r.stored_config(), c.with_library_content(&lib.content_hash()));
    }

    #[tokio::test]
    async fn dependencies_are_refused_by_field_and_kind() {
        let e = resolve(Some("u"), JobKind::Uncoordinated).await.err().unwrap();
        assert_eq!(
            format!("{e:#}"),
            "regression.decoupled_values: only a coordinated job takes decoupled-value features (remove it for --baseline uncoordinated)"
        );
        let e = format!(
            "{:#}",
            resolve(Some("nope"), JobKind::Coordinated).await.err().unwrap()
        );
        assert!(
            e.starts_with("regression.decoupled_values = \"nope\": job `nope` not found"),
            "{e}"
        );
        let hex = "0".repeat(64);
        let content = format!("{LIBRARY_CONTENT_PREFIX}{hex}");
        let e = format!(
            "{:#}",
            resolve(Some(&content), JobKind::Coordinated).await.err().unwrap()
        );
        assert!(
            e.starts_with(&format!("regression.decoupled_values = {content}: ")),
            "{e}"
        );
    }
}
