//! What a worker is started with: the coordinator, its token, threads,
//! the store, and the test hooks.

use crate::chaos::Chaos;
use std::time::Duration;
use tandem::store::PolicyStore;

/// How the worker reaches the store.
#[derive(Clone)]
pub enum StoreChoice {
    /// Open the URL the coordinator names (or this override).
    Url(Option<String>),
    /// An already open handle (in-process workers share the coordinator's).
    Handle(PolicyStore),
}

#[derive(Clone)]
pub struct WorkerOptions {
    /// `http://host:port` or `https://host:port`.
    pub coordinator: String,
    pub token: String,
    pub threads: usize,
    pub name: String,
    pub store: StoreChoice,
    /// PEM CA certificate to trust for an `https://` coordinator.
    pub ca_cert: Option<Vec<u8>>,
    /// Tasks asked for per lease [default: sized for about 150 ms of work].
    pub max_tasks: Option<u32>,
    /// Give up when the coordinator is unreachable this long.
    pub give_up_after: Duration,
    pub chaos: Chaos,
    /// Test-only pacing: every task also sleeps this long on its pool
    /// thread, so the end-to-end fault scenarios see steps that last
    /// seconds whatever the speed of the code (zero otherwise).
    pub task_delay: Duration,
}
