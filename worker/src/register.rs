//! Registration (connecting with retry, the refusals that are final), the
//! store the coordinator names (or the worker's override) and the job's
//! input blobs, with one sentence for the errors a wrong store gives.

use crate::{StoreChoice, Worker};
use anyhow::{anyhow, bail, Result};
use std::time::{Duration, Instant};
use tandem::store::{PolicyStore, StoreError};
use tandem_proto::{pb, Client, PROTOCOL_VERSION};
use tokio::sync::watch;
use tonic::Code;

impl Worker {
    /// A channel to the coordinator, with the job token.
    async fn connect(&self) -> Result<Client> {
        let o = &self.opts;
        Ok(tandem_proto::connect(&o.coordinator, o.ca_cert.as_deref(), &o.token).await?)
    }

    /// Connects and registers, retrying while the coordinator is not
    /// reachable (it may start after the worker, or restart on a resume).
    pub(crate) async fn register(
        &self,
        stop: &mut watch::Receiver<bool>,
    ) -> Result<Option<(Client, pb::RegisterReply)>> {
        let t0 = Instant::now();
        let mut delay = Duration::from_millis(100);
        loop {
            if *stop.borrow() {
                return Ok(None);
            }
            let attempt = async {
                let mut c = self.connect().await?;
                let r = c
                    .register(pb::RegisterRequest {
                        protocol_version: PROTOCOL_VERSION,
                        name: self.opts.name.clone(),
                        threads: self.opts.threads as u32,
                    })
                    .await?
                    .into_inner();
                Ok::<_, anyhow::Error>((c, r))
            };
            match attempt.await {
                Ok(v) => return Ok(Some(v)),
                Err(e) => {
                    // Refusals are final: retrying cannot fix a token or a version.
                    if let Some(s) = e.downcast_ref::<tonic::Status>() {
                        if matches!(
                            s.code(),
                            Code::Unauthenticated | Code::FailedPrecondition | Code::PermissionDenied
                        ) {
                            bail!(
                                "coordinator {} refused this worker: {}",
                                self.opts.coordinator,
                                s.message()
                            );
                        }
                    }
                    let text = format!("{e:#}");
                    if tandem_proto::not_grpc(&text) {
                        bail!(
                            "{}",
                            tandem_proto::not_grpc_message(&self.opts.coordinator, &text)
                        );
                    }
                    if t0.elapsed() > self.opts.give_up_after {
                        return Err(e.context(format!(
                            "coordinator {} unreachable for {:.0} s",
                            self.opts.coordinator,
                            t0.elapsed().as_secs_f64()
                        )));
                    }
                    tracing::debug!(error = %format!("{e:#}"), "coordinator not reachable yet");
                }
            }
            tokio::select! {
                _ = tokio::time::sleep(delay) => {}
                _ = stop.changed() => {}
            }
            delay = (delay * 2).min(Duration::from_secs(2));
        }
    }

    pub(crate) async fn store(&self, inputs: &pb::JobInputs) -> Result<PolicyStore> {
        match &self.opts.store {
            StoreChoice::Handle(s) => Ok(s.clone()),
            StoreChoice::Url(over) => {
                let url = over.clone().unwrap_or_else(|| inputs.store_url.clone());
                if url == "memory://" {
                    bail!("the coordinator's store is memory://, which a separate worker process cannot reach; give the workers a shared store (--store)");
                }
                // Read-only: a mistyped directory must not become a new,
                // empty store.
                PolicyStore::open_existing(&url).map_err(|e| match e {
                    StoreError::Open { msg, .. } => anyhow!("{}: {msg}", self.store_name(&url)),
                    e => anyhow!("{}: {e}", self.store_name(&url)),
                })
            }
        }
    }

    /// How errors name the store: the `--store` override, or the
    /// coordinator's URL as this worker opened it.
    fn store_name(&self, url: &str) -> String {
        match &self.opts.store {
            StoreChoice::Url(Some(_)) => format!("the worker's --store {url}"),
            _ => format!("the coordinator's store {url}"),
        }
    }

    /// A job input blob, with one sentence for the errors a wrong store
    /// gives (the blob is absent): its hash, what it is, which store.
    pub(crate) async fn input_blob(
        &self,
        store: &PolicyStore,
        inputs: &pb::JobInputs,
        hex: &str,
        what: &str,
    ) -> Result<Vec<u8>> {
        let url = store.url();
        store.get_blob(hex).await.map_err(|e| match &e {
            StoreError::Object {
                source: object_store::Error::NotFound { .. },
                ..
            } => {
                let hint = match &self.opts.store {
                    StoreChoice::Url(Some(_)) => format!(
                        "the worker's store is not the coordinator's ({})",
                        inputs.store_url
                    ),
                    _ => "this worker does not see the coordinator's store there; give it the \
                          same store as it reaches it with --store"
                        .to_string(),
                };
                anyhow!(
                    "{} has no blob {hex} (the job's {what}): {hint}",
                    self.store_name(url)
                )
            }
            // StoreError's Display already holds its cause: no chain.
            _ => anyhow!(
                "{}: reading the job's {what} (blob {hex}): {e}",
                self.store_name(url)
            ),
        })
    }
}
