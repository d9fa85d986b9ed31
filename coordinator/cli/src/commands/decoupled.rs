//! `regression.decoupled_values` (SPEC 6.1): the uncoordinated job a
//! coordinated job takes its feature tables from, resolved to content.
//!
//! A config names the baseline job; the job stores the tables built from
//! it as a blob and its config as `sha256:<that blob>`, so the digest, a
//! resume and every worker see content, never a job name that could be
//! retrained under them.

use anyhow::{bail, Context, Result};
use std::sync::Arc;
use std::time::Instant;
use tandem::decoupled::{DecoupledError, DecoupledValues};
use tandem::model::config::Config;
use tandem::store::PolicyStore;
use tandem::uncoordinated::{StepTables, UncoordinatedContext};
use tandem::RollLibrary;

/// The config as the job stores it and the feature tables it names (none
/// without `decoupled_values`). A job name is looked up in `store`, checked
/// (complete, same model, long enough horizon) and turned into tables.
pub fn resolve(
    store: &PolicyStore,
    rt: &tokio::runtime::Runtime,
    cfg: &Config,
) -> Result<(Config, Option<Arc<DecoupledValues>>)> {
    let Some(name) = cfg.regression.decoupled_values.clone() else {
        return Ok((cfg.clone(), None));
    };
    let field = "regression.decoupled_values";
    if let Some(hex) = cfg.regression.decoupled_blob() {
        let bytes = rt
            .block_on(store.get_blob(hex))
            .with_context(|| format!("{field} = {name}"))?;
        let d = DecoupledValues::from_bytes(&bytes).with_context(|| format!("{field} = {name}"))?;
        return Ok((cfg.clone(), Some(Arc::new(d))));
    }
    let (m, p) = super::policy::load_uncoordinated_policy(store, rt, &name)
        .with_context(|| format!("{field} = \"{name}\""))?;
    super::policy::same_model(&format!("{field} = \"{name}\""), &p.config, cfg, "this job's")?;
    let lib_bytes = rt.block_on(store.get_blob(&m.roll_library_blob))?;
    let origin = format!("roll library blob {} of job `{name}`", m.roll_library_blob);
    let lib = RollLibrary::from_csv_bytes(lib_bytes, &origin, &p.config)?;
    let ctx = UncoordinatedContext::new(&p.config, &lib)?;
    let t0 = Instant::now();
    eprintln!(
        "decoupled-value features: Q_unc of job `{name}` (K = {}) for {} steps ...",
        ctx.horizon, cfg.timing.horizon
    );
    let read = |t: usize, a: usize| -> Result<_> {
        if t == ctx.horizon {
            return Ok(ctx.terminal(a)?);
        }
        let Some(index) = m.steps.get(&t) else {
            bail!("job `{name}` has no committed step {t}");
        };
        let tables = StepTables::from_bytes(&rt.block_on(store.get_blob(index))?, t)?;
        let bytes = rt.block_on(store.get_blob(&tables.tables[a]))?;
        Ok(ctx.decode_table(&bytes, a, t)?)
    };
    let d = DecoupledValues::build(&ctx, &p.digest(), cfg.timing.horizon, |t, a| {
        read(t, a).map_err(|e| DecoupledError::Invalid(format!("{e:#}")))
    })
    .with_context(|| format!("{field} = \"{name}\""))?;
    let hex = rt.block_on(store.put_blob(&d.to_bytes()?))?;
    eprintln!(
        "decoupled-value tables: blob {hex} ({:.1} s)",
        t0.elapsed().as_secs_f64()
    );
    let mut stored = cfg.clone();
    stored.regression.decoupled_values =
        Some(format!("{}{hex}", tandem::model::config::LIBRARY_CONTENT_PREFIX));
    Ok((stored, Some(Arc::new(d))))
}
