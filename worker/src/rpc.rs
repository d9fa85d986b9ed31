//! The lease loop's round trips: asking for a lease, submitting one
//! lease's results, waiting for a submission, and telling a coordinator
//! that restarted or is gone (register again) from other errors.

use crate::heartbeat::{lock, Held};
use crate::Exit;
use anyhow::{bail, Context, Result};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};
use tandem_proto::{pb, Client};
use tonic::Code;

/// What a lease request came back with.
pub(crate) enum Reply {
    Lease(pb::Lease),
    Wait(Duration),
    Done(Exit),
    /// The coordinator restarted or is gone (register again).
    Lost(String),
}

/// Everything a lease request needs, cheap to clone into a future.
pub(crate) struct LeaseAsk {
    pub(crate) client: Client,
    pub(crate) worker_id: u64,
    pub(crate) max_tasks: u32,
}

impl LeaseAsk {
    pub(crate) async fn lease(&self) -> Result<Reply> {
        let t0 = Instant::now();
        let reply = self
            .client
            .clone()
            .lease(pb::LeaseRequest {
                worker_id: self.worker_id,
                max_tasks: self.max_tasks,
            })
            .await;
        tracing::debug!(ms = t0.elapsed().as_secs_f64() * 1e3, "lease request");
        let reply = match reply {
            Ok(r) => r.into_inner(),
            Err(s) if coordinator_lost(&s) => return Ok(Reply::Lost(s.message().to_string())),
            Err(s) => bail!("lease: {}", s.message()),
        };
        Ok(match reply.outcome {
            Some(pb::lease_reply::Outcome::Done(d)) => Reply::Done(if d.error.is_empty() {
                Exit::Complete(d.policy_digest)
            } else {
                Exit::JobFailed(d.error)
            }),
            Some(pb::lease_reply::Outcome::Wait(w)) => {
                Reply::Wait(Duration::from_millis(w.retry_after_ms.clamp(10, 5000) as u64))
            }
            Some(pb::lease_reply::Outcome::Lease(l)) => Reply::Lease(l),
            None => bail!("coordinator sent an empty lease reply"),
        })
    }
}

/// Submits one lease's results, unless the lease was lost meanwhile, and
/// stops heartbeating it.
pub(crate) async fn submit(
    mut client: Client,
    worker_id: u64,
    (lease_id, k): (u64, u32),
    requests: Vec<pb::SubmitRequest>,
    lost: Arc<AtomicBool>,
    held: Held,
) -> Result<()> {
    let t0 = Instant::now();
    let r = async {
        if lost.load(Ordering::Relaxed) {
            tracing::warn!(lease = lease_id, "lease lost while working; results dropped");
            return Ok(());
        }
        for mut req in requests {
            req.worker_id = worker_id;
            req.lease_id = lease_id;
            match client.submit(req).await {
                Ok(r) => {
                    let r = r.into_inner();
                    tracing::debug!(
                        k,
                        lease = lease_id,
                        accepted = r.accepted,
                        ignored = r.ignored,
                        "submitted"
                    );
                }
                Err(s) if s.code() == Code::InvalidArgument => {
                    // Our own result was refused; the lease is void and the
                    // coordinator leases the tasks again.
                    tracing::error!(error = s.message(), "coordinator rejected a result");
                    return Ok(());
                }
                Err(s) => return Err(anyhow::Error::from(s)),
            }
        }
        Ok(())
    }
    .await;
    lock(&held).remove(&lease_id);
    tracing::debug!(lease = lease_id, ms = t0.elapsed().as_secs_f64() * 1e3, "submit");
    r
}

/// Waits for a submission: `Ok(Some(why))` when the coordinator was lost
/// on the way (register again), an error for anything else.
pub(crate) async fn settle(h: tokio::task::JoinHandle<Result<()>>) -> Result<Option<String>> {
    match h.await.context("submission task")? {
        Ok(()) => Ok(None),
        Err(e) => match e.downcast_ref::<tonic::Status>() {
            Some(s) if coordinator_lost(s) => Ok(Some(s.message().to_string())),
            _ => Err(e),
        },
    }
}

/// The coordinator restarted or is gone: register again (a resumed
/// coordinator does not know this worker's id).
fn coordinator_lost(s: &tonic::Status) -> bool {
    matches!(
        s.code(),
        Code::NotFound | Code::Unavailable | Code::Unknown | Code::Cancelled
    )
}
