//! The session's heartbeats: one task naming every lease held, which
//! flags a lease (or all of them, when the job is over) the coordinator
//! says is gone.

use std::collections::HashMap;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;
use tandem_proto::{pb, Client};

/// The leases this worker holds, each with the flag its heartbeats set
/// once the coordinator says the lease (or the job) is gone.
pub(crate) type Held = Arc<std::sync::Mutex<HashMap<u64, Arc<AtomicBool>>>>;

pub(crate) fn lock(h: &Held) -> std::sync::MutexGuard<'_, HashMap<u64, Arc<AtomicBool>>> {
    // The map holds flags only: a panic elsewhere cannot leave it torn.
    h.lock().unwrap_or_else(|p| p.into_inner())
}

/// Aborts a background task when the session that owns it ends.
pub(crate) struct AbortOnDrop(pub(crate) tokio::task::JoinHandle<()>);

impl Drop for AbortOnDrop {
    fn drop(&mut self) {
        self.0.abort();
    }
}

/// Heartbeats for the whole session, naming every lease held, so a long
/// lease (and the fetch of what it needs) stays alive and the worker stays
/// live between leases.
pub(crate) fn spawn_heartbeats(
    mut c: Client,
    worker_id: u64,
    every: Duration,
    held: Held,
) -> tokio::task::JoinHandle<()> {
    tokio::spawn(async move {
        let mut tick = tokio::time::interval(every);
        tick.tick().await;
        loop {
            tick.tick().await;
            let lease_ids: Vec<u64> = lock(&held).keys().copied().collect();
            match c.heartbeat(pb::HeartbeatRequest { worker_id, lease_ids }).await {
                Ok(r) => {
                    let r = r.into_inner();
                    let held = lock(&held);
                    for (id, flag) in held.iter() {
                        if r.job_over || r.lost_lease_ids.contains(id) {
                            flag.store(true, Ordering::Relaxed);
                        }
                    }
                }
                Err(e) => tracing::debug!(error = e.message(), "heartbeat failed"),
            }
        }
    })
}
