//! What a worker keeps between leases, all of it read back from the store
//! by content hash: the job context (keyed by kind and input blobs), the
//! later steps `Q_{k+1..}` and the uncoordinated `V_{k+1}` tables (keyed by
//! blob hash; older steps dropped as the pass moves down).

use crate::Worker;
use anyhow::{bail, Context, Result};
use std::collections::HashMap;
use std::sync::Arc;
use std::time::Instant;
use tandem::decoupled::DecoupledValues;
use tandem::rmc::policy::{StepBlob, StepQ};
use tandem::rmc::training::TrainingContext;
use tandem::store::{JobKind, PolicyStore};
use tandem::uncoordinated::{UncoordinatedContext, ValueTable};
use tandem::{Config, RollLibrary};
use tandem_proto::pb;

/// What a job's tasks run in.
#[derive(Clone)]
pub(crate) enum JobModel {
    Cells(Arc<TrainingContext>),
    Chunks(Arc<UncoordinatedContext>),
}

/// A job's context, built once per (kind, config, roll library) and reused.
pub(crate) struct JobCache {
    key: (JobKind, String, String),
    model: JobModel,
    /// Decoded later steps by blob hash.
    steps: HashMap<String, Arc<StepQ>>,
    /// The `Q_{k+1..}` slice of the step being worked on.
    later: Option<(usize, Vec<String>, Arc<Vec<StepQ>>)>,
    /// Uncoordinated: decoded `V_{k+1}` tables by blob hash (`terminal/<a>`
    /// for the computed `V_K`); only the current step's are kept (a paper
    /// table is ~85 MB).
    tables: HashMap<String, Arc<ValueTable>>,
}

impl Worker {
    /// Decoupled-value tables (features or a policy-iteration base) from
    /// their input blob, errors naming the blob.
    async fn decoupled_tables(
        &self,
        store: &PolicyStore,
        inputs: &pb::JobInputs,
        hex: &str,
        what: &str,
    ) -> Result<Arc<DecoupledValues>> {
        let bytes = self.input_blob(store, inputs, hex, what).await?;
        let d = DecoupledValues::from_bytes(&bytes).with_context(|| format!("{what} blob {hex}"))?;
        Ok(Arc::new(d))
    }

    /// The job context for these inputs, built once.
    pub(crate) async fn context(&mut self, store: &PolicyStore, inputs: &pb::JobInputs) -> Result<JobModel> {
        let kind = inputs.job_kind()?;
        let key = (kind, inputs.config_blob.clone(), inputs.roll_library_blob.clone());
        if let Some(c) = &self.cache {
            if c.key == key {
                return Ok(c.model.clone());
            }
        }
        let cfg_bytes = self
            .input_blob(store, inputs, &inputs.config_blob, "config")
            .await?;
        let lib_bytes = self
            .input_blob(store, inputs, &inputs.roll_library_blob, "roll library")
            .await?;
        let cfg = Config::from_toml_bytes(cfg_bytes, &format!("config blob {}", inputs.config_blob))?;
        let lib = RollLibrary::from_csv_bytes(
            lib_bytes,
            &format!("roll library blob {}", inputs.roll_library_blob),
            &cfg,
        )?;
        if lib.content_hash() != inputs.roll_library_hash {
            bail!(
                "roll library blob {} hashes to {}, not the job's {}",
                inputs.roll_library_blob,
                lib.content_hash(),
                inputs.roll_library_hash
            );
        }
        // Decoupled-value feature tables (SPEC 6.1) and policy
        // iteration's base tables (SPEC 7.2), job inputs named by content
        // in the config; one blob read once when both name it.
        let features_hex = cfg.regression.decoupled_blob();
        let base_hex = cfg.iteration.as_ref().and_then(|it| it.base_blob());
        let decoupled = match features_hex {
            Some(hex) => Some(
                self.decoupled_tables(store, inputs, hex, "decoupled-value tables")
                    .await?,
            ),
            None => None,
        };
        let base = match (base_hex, &decoupled) {
            (Some(hex), Some(d)) if Some(hex) == features_hex => Some(Arc::clone(d)),
            (Some(hex), _) => Some(
                self.decoupled_tables(store, inputs, hex, "base policy tables")
                    .await?,
            ),
            (None, _) => None,
        };
        let pool = Arc::clone(&self.pool);
        let t0 = Instant::now();
        let model = tokio::task::spawn_blocking(move || {
            pool.install(|| match kind {
                JobKind::Coordinated => TrainingContext::with_inputs(&cfg, &lib, decoupled, base)
                    .map(|c| JobModel::Cells(Arc::new(c)))
                    .map_err(anyhow::Error::from),
                JobKind::Uncoordinated => UncoordinatedContext::new(&cfg, &lib)
                    .map(|c| JobModel::Chunks(Arc::new(c)))
                    .map_err(anyhow::Error::from),
            })
        })
        .await
        .context("building the job context")??;
        tracing::info!(
            secs = t0.elapsed().as_secs_f64(),
            job = inputs.job,
            %kind,
            "job context built"
        );
        self.cache = Some(JobCache {
            key,
            model: model.clone(),
            steps: HashMap::new(),
            later: None,
            tables: HashMap::new(),
        });
        Ok(model)
    }

    /// `Q_{k+1..K-1}` for a lease, from cache or store.
    pub(crate) async fn later(
        &mut self,
        store: &PolicyStore,
        ctx: &TrainingContext,
        lease: &pb::Lease,
    ) -> Result<Arc<Vec<StepQ>>> {
        let k = lease.k as usize;
        let hexes: Vec<String> = lease.later.iter().map(|l| l.blob.clone()).collect();
        let Some(cache) = self.cache.as_mut() else {
            bail!("internal: no job context");
        };
        if let Some((ck, ch, v)) = &cache.later {
            if *ck == k && *ch == hexes {
                return Ok(Arc::clone(v));
            }
        }
        let (n_rp, n_cells) = (ctx.roll_pairs().len(), ctx.n_cells());
        let mut out = Vec::with_capacity(lease.later.len());
        for (i, l) in lease.later.iter().enumerate() {
            if l.k as usize != k + 1 + i {
                bail!("lease names later steps out of order (step {} at place {i})", l.k);
            }
            let q = match cache.steps.get(&l.blob) {
                Some(q) => Arc::clone(q),
                None => {
                    let bytes = store.get_blob(&l.blob).await?;
                    let b = StepBlob::from_bytes(&bytes, l.k as usize, n_rp, n_cells)
                        .with_context(|| format!("step {} blob {}", l.k, l.blob))?;
                    let q = Arc::new(b.q);
                    cache.steps.insert(l.blob.clone(), Arc::clone(&q));
                    q
                }
            };
            out.push((*q).clone());
        }
        // Steps no longer named are not needed again (the pass moves down).
        cache.steps.retain(|h, _| hexes.contains(h));
        let v = Arc::new(out);
        cache.later = Some((k, hexes, Arc::clone(&v)));
        Ok(v)
    }

    /// The `V_{k+1}` tables a chunk lease needs, by altitude index: from
    /// cache, the store (verified, checked against the grid) or, for
    /// `k + 1 = K`, computed.
    pub(crate) async fn tables(
        &mut self,
        store: &PolicyStore,
        ctx: &Arc<UncoordinatedContext>,
        lease: &pb::Lease,
        altitudes: &[usize],
    ) -> Result<HashMap<usize, Arc<ValueTable>>> {
        let k = lease.k as usize;
        if k >= ctx.horizon {
            bail!("lease for step {k}, beyond the horizon {}", ctx.horizon);
        }
        let Some(cache) = self.cache.as_mut() else {
            bail!("internal: no job context");
        };
        let mut out = HashMap::new();
        if k + 1 == ctx.horizon {
            for &a in altitudes {
                let name = format!("terminal/{a}");
                let t = match cache.tables.get(&name) {
                    Some(t) => Arc::clone(t),
                    None => {
                        let t = Arc::new(ctx.terminal(a)?);
                        cache.tables.insert(name, Arc::clone(&t));
                        t
                    }
                };
                out.insert(a, t);
            }
        } else {
            for r in &lease.next_tables {
                let a = r.altitude as usize;
                if r.k as usize != k + 1 || a >= 2 {
                    bail!(
                        "lease for step {k} names table V_{} of altitude index {a}; it needs V_{} of altitude 0 or 1",
                        r.k,
                        k + 1
                    );
                }
                let t = match cache.tables.get(&r.blob) {
                    Some(t) => Arc::clone(t),
                    None => {
                        let bytes = store.get_blob(&r.blob).await?;
                        let ctx2 = Arc::clone(ctx);
                        let t = tokio::task::spawn_blocking(move || ctx2.decode_table(&bytes, a, k + 1))
                            .await
                            .context("decoding a value table")?
                            .with_context(|| format!("V_{} table blob {}", k + 1, r.blob))?;
                        let t = Arc::new(t);
                        cache.tables.insert(r.blob.clone(), Arc::clone(&t));
                        t
                    }
                };
                out.insert(a, t);
            }
        }
        // The pass moves down: tables of later steps are not needed again.
        cache.tables.retain(|_, t| t.k == k + 1);
        Ok(out)
    }
}
