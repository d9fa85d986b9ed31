//! Test-only fault injection and pacing, compiled only with the
//! `test-hooks` feature (the end-to-end fault tests drive real processes
//! with these; a release build has none of it).

use crate::heartbeat::AbortOnDrop;
use crate::session::Outcome;
use crate::Worker;
use std::time::Duration;
use tandem_proto::pb;

/// Test-only fault injection (the end-to-end fault tests drive real
/// processes with these; nothing else should set them).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Chaos {
    #[default]
    None,
    /// Report the first task of the first lease as a retryable failure.
    FailOnce,
    /// After the first lease is granted, stop heartbeating and never
    /// submit (a hung process that still holds its connection).
    Hang,
    /// Submit a result with a wrong number of coefficients (or, for a
    /// chunk, values) once.
    Malformed,
}

impl std::str::FromStr for Chaos {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "" | "none" => Ok(Chaos::None),
            "fail-once" => Ok(Chaos::FailOnce),
            "hang" => Ok(Chaos::Hang),
            "malformed" => Ok(Chaos::Malformed),
            _ => Err(format!(
                "unknown chaos mode `{s}` (none, fail-once, hang, malformed)"
            )),
        }
    }
}

impl Worker {
    /// The chaos to apply to the first result of a lease, once per process.
    fn chaos_now(&mut self) -> Chaos {
        match self.opts.hooks.chaos {
            c @ (Chaos::FailOnce | Chaos::Malformed) if !self.chaos_used => {
                self.chaos_used = true;
                c
            }
            _ => Chaos::None,
        }
    }

    /// This process's chaos applied to a lease's outcomes: to the first,
    /// when it is a success, a reported retryable failure, or the result
    /// broken by `malform`.
    pub(crate) fn chaos<K, R>(
        &mut self,
        mut results: Vec<Outcome<K, R>>,
        malform: impl Fn(&mut R),
    ) -> Vec<Outcome<K, R>> {
        let Some((_, _, first)) = results.first_mut() else {
            return results;
        };
        if first.is_ok() {
            match self.chaos_now() {
                Chaos::FailOnce => {
                    tracing::warn!("chaos: reporting a retryable failure");
                    *first = Err((
                        pb::FailureKind::Retryable,
                        "chaos: injected retryable failure".into(),
                    ));
                }
                Chaos::Malformed => {
                    if let Ok(res) = first {
                        tracing::warn!("chaos: sending a malformed result");
                        malform(res);
                    }
                }
                Chaos::None | Chaos::Hang => {}
            }
        }
        results
    }

    /// [`Chaos::Hang`]: once a lease is granted, stop heartbeating and
    /// never return (a hung process that still holds its connection).
    pub(crate) async fn hang_if_asked(&mut self, heartbeats: &AbortOnDrop) {
        if self.opts.hooks.chaos == Chaos::Hang {
            tracing::warn!("chaos: hanging with a lease");
            self.hung = true;
            heartbeats.0.abort();
            std::future::pending::<()>().await;
        }
    }
}

/// The test-only pause of [`crate::TestHooks::task_delay`].
pub(crate) fn pace(delay: Duration) {
    if !delay.is_zero() {
        std::thread::sleep(delay);
    }
}
