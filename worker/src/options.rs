//! What a worker is started with: the coordinator, its token, threads,
//! the store, and the test hooks (empty without the `test-hooks` feature).

use std::time::Duration;
use tandem::store::PolicyStore;

#[cfg(feature = "test-hooks")]
use crate::chaos::Chaos;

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
    /// Test-only fault injection and pacing: `TestHooks::default()` (none)
    /// outside the end-to-end tests.
    pub hooks: TestHooks,
}

/// The end-to-end tests' fault injection and pacing. Its fields exist only
/// with the `test-hooks` feature, which every test build turns on (the
/// crate's dev-dependency on itself) and a release build leaves out;
/// without it the struct is empty and the worker has no way to turn a hook
/// on.
///
/// Built with `default()` (and, with the feature, `TestHooks::new`), never
/// a struct literal, so a crate compiles whether or not cargo's feature
/// unification turned the feature on for it.
#[derive(Debug, Clone, Default)]
#[non_exhaustive]
pub struct TestHooks {
    #[cfg(feature = "test-hooks")]
    pub chaos: Chaos,
    /// Every task also sleeps this long on its pool thread, so the
    /// end-to-end fault scenarios see steps that last seconds whatever the
    /// speed of the code (zero otherwise).
    #[cfg(feature = "test-hooks")]
    pub task_delay: Duration,
}

#[cfg(feature = "test-hooks")]
impl TestHooks {
    pub fn new(chaos: Chaos, task_delay: Duration) -> Self {
        TestHooks { chaos, task_delay }
    }
}
