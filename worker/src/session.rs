//! One registration's lease loop, written once over [`LeaseKind`] (the
//! job's kind is matched in `run`): pipelined, so the pool computes lease
//! `n` while the runtime submits lease `n - 1` and asks for lease `n + 1`;
//! one lease's computation on the pool (its later-step inputs fetched,
//! the tasks run, the results packed into submissions).

use crate::heartbeat::{lock, spawn_heartbeats, AbortOnDrop, Held};
use crate::rpc::{settle, submit, LeaseAsk, Reply};
use crate::sizer::LeaseSizer;
use crate::{Exit, Worker};
use anyhow::Result;
use rayon::prelude::*;
use std::future::Future;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};
use tandem::regress::lasso::LassoWorkspace;
use tandem::rmc::policy::StepQ;
use tandem::rmc::training::{TaskKey, TrainingContext};
use tandem::store::PolicyStore;
use tandem::uncoordinated::{NextTables, UncoordinatedContext, UncoordinatedTask};
use tandem_proto::{pb, Client, TaskId, WireProblem, MAX_RESULT_BYTES};
use tokio::sync::watch;

/// One task's result or classified failure, with its attempt.
pub(crate) type Outcome<K, R> = (K, u32, Result<R, (pb::FailureKind, String)>);

impl Worker {
    /// One registration's lease loop for a job of kind `P`: `None` when
    /// the coordinator was lost (register again).
    pub(crate) async fn session<P: LeaseKind>(
        &mut self,
        ctx: &Arc<P>,
        client: &Client,
        reg: &pb::RegisterReply,
        store: &PolicyStore,
        stop: &mut watch::Receiver<bool>,
    ) -> Result<Option<Exit>> {
        let worker_id = reg.worker_id;
        let hb = Duration::from_millis(reg.heartbeat_interval_ms.clamp(50, 60_000) as u64);
        let mut sizer = LeaseSizer::new(self.opts.max_tasks, self.opts.threads);
        let held = Held::default();
        // Held to the session's end (dropping it stops the heartbeats);
        // only the test hooks' hang touches it otherwise.
        #[cfg_attr(not(feature = "test-hooks"), allow(unused_variables))]
        let heartbeats = AbortOnDrop(spawn_heartbeats(client.clone(), worker_id, hb, held.clone()));
        let mut ask = LeaseAsk {
            client: client.clone(),
            worker_id,
            max_tasks: sizer.tasks(),
        };
        // A granted lease not yet started, and the submission in flight.
        let mut next: Option<pb::Lease> = None;
        let mut submitting: Option<tokio::task::JoinHandle<Result<()>>> = None;
        loop {
            let lease = match next.take() {
                Some(l) => l,
                None => {
                    // Nothing prefetched: settle the last submission first
                    // (its results may be what completes the step).
                    if let Some(h) = submitting.take() {
                        if let Some(lost) = settle(h).await? {
                            tracing::warn!(error = lost, "lost the coordinator; registering again");
                            return Ok(None);
                        }
                    }
                    if *stop.borrow() {
                        return Ok(Some(Exit::Shutdown));
                    }
                    match ask.lease().await? {
                        Reply::Lease(l) => l,
                        Reply::Done(exit) => return Ok(Some(exit)),
                        Reply::Lost(e) => {
                            tracing::warn!(error = e, "lost the coordinator; registering again");
                            return Ok(None);
                        }
                        Reply::Wait(d) => {
                            tokio::select! {
                                _ = tokio::time::sleep(d) => {}
                                _ = stop.changed() => {}
                            }
                            continue;
                        }
                    }
                }
            };
            #[cfg(feature = "test-hooks")]
            self.hang_if_asked(&heartbeats).await;
            let lost = Arc::new(AtomicBool::new(false));
            lock(&held).insert(lease.lease_id, Arc::clone(&lost));
            // Compute this lease; meanwhile finish the previous
            // submission and, unless stopping, ask for the next lease.
            let prev = submitting.take();
            let prefetch = !*stop.borrow();
            let t0 = Instant::now();
            let (submitted, (prev, reply)) = tokio::join!(
                async {
                    let r = self.compute(store, ctx, &lease, &lost).await;
                    sizer.observe(lease.tasks.len(), t0.elapsed());
                    // Submit at once, not after the prefetch: near a
                    // step's end the prefetch long-polls until these
                    // very results complete the step.
                    match r {
                        Ok(requests) => Ok(tokio::spawn(submit(
                            client.clone(),
                            worker_id,
                            (lease.lease_id, lease.k),
                            requests,
                            Arc::clone(&lost),
                            held.clone(),
                        ))),
                        Err(e) => {
                            lock(&held).remove(&lease.lease_id);
                            Err(e)
                        }
                    }
                },
                async {
                    let prev = match prev {
                        Some(h) => Some(settle(h).await),
                        None => None,
                    };
                    let reply = if prefetch { Some(ask.lease().await) } else { None };
                    (prev, reply)
                }
            );
            submitting = Some(submitted?);
            if let Some(p) = prev {
                if let Some(e) = p? {
                    tracing::warn!(error = e, "lost the coordinator; registering again");
                    return Ok(None);
                }
            }
            ask.max_tasks = sizer.tasks();
            match reply.transpose()? {
                None => {}
                Some(Reply::Lease(l)) => next = Some(l),
                Some(Reply::Wait(_)) => {}
                Some(Reply::Done(exit)) => {
                    if let Some(h) = submitting.take() {
                        let _ = settle(h).await;
                    }
                    return Ok(Some(exit));
                }
                Some(Reply::Lost(e)) => {
                    if let Some(h) = submitting.take() {
                        let _ = settle(h).await;
                    }
                    tracing::warn!(error = e, "lost the coordinator; registering again");
                    return Ok(None);
                }
            }
        }
    }

    /// One lease's results (or classified failures), computed on the pool,
    /// as submissions of at most `MAX_RESULT_BYTES` of results each (the
    /// coordinator already caps a chunk lease at that; splitting keeps the
    /// limit whatever it grants).
    async fn compute<P: LeaseKind>(
        &mut self,
        store: &PolicyStore,
        ctx: &Arc<P>,
        lease: &pb::Lease,
        lost: &Arc<AtomicBool>,
    ) -> Result<Vec<pb::SubmitRequest>> {
        let t0 = Instant::now();
        let tasks = lease
            .tasks
            .iter()
            .map(|t| Ok((P::task(t.task_id(), "tasks.id")?, t.attempt)))
            .collect::<Result<Vec<_>, tandem_proto::ConvertError>>()?;
        let results = match P::later(self, store, ctx, lease, &tasks).await {
            // The store being unreachable is transient: hand the tasks back.
            Err(e) => retryable(&tasks, &format!("{e:#}")),
            Ok(later) => {
                let ctx = Arc::clone(ctx);
                // Every task error is a property of the task's inputs (a
                // fit that does not converge, a task outside the job):
                // retrying the same pure function gives the same error,
                // so the coordinator bounds these. Transient trouble
                // (store reads) is classified retryable above.
                self.run_tasks(&tasks, lost, move |ws, t| {
                    ctx.run_task(ws, &later, t)
                        .map_err(|e| (pb::FailureKind::Deterministic, e.to_string()))
                })
                .await
            }
        };
        #[cfg(feature = "test-hooks")]
        let results = self.chaos(results, P::malform);
        let mut out = vec![pb::SubmitRequest::default()];
        let mut bytes = 0usize;
        for item in outcomes_to_send(results, P::task_id) {
            let n = item.as_ref().map_or(0, |(rec, _)| P::payload_bytes(rec));
            if bytes > 0 && bytes + n > MAX_RESULT_BYTES {
                out.push(pb::SubmitRequest::default());
                bytes = 0;
            }
            bytes += n;
            if let Some(req) = out.last_mut() {
                match item {
                    Ok((rec, a)) => P::push(req, &rec, a),
                    Err(f) => req.failures.push(f),
                }
            }
        }
        tracing::debug!(
            k = lease.k,
            lease = lease.lease_id,
            tasks = lease.tasks.len(),
            ms = t0.elapsed().as_secs_f64() * 1e3,
            "computed"
        );
        Ok(out)
    }

    /// Runs a lease's tasks on the pool, each with `run` (given a fit
    /// workspace, which grid chunks leave unused): what both kinds share.
    /// Tasks of a lease the coordinator took back are skipped, the test
    /// pause applies (the `test-hooks` feature), and a panic fails every
    /// task deterministically.
    async fn run_tasks<K, R>(
        &self,
        tasks: &[(K, u32)],
        lost: &Arc<AtomicBool>,
        run: impl Fn(&mut LassoWorkspace, K) -> Result<R, (pb::FailureKind, String)> + Send + Sync + 'static,
    ) -> Vec<Outcome<K, R>>
    where
        K: Copy + Send + Sync + 'static,
        R: Send + 'static,
    {
        let lost2 = Arc::clone(lost);
        let tasks2 = tasks.to_vec();
        #[cfg(feature = "test-hooks")]
        let delay = self.opts.hooks.task_delay;
        let computed = on_pool(&self.pool, move || {
            tasks2
                .par_iter()
                .map_init(LassoWorkspace::default, |ws, &(t, a)| {
                    if lost2.load(Ordering::Relaxed) {
                        return (t, a, None);
                    }
                    #[cfg(feature = "test-hooks")]
                    crate::chaos::pace(delay);
                    (t, a, Some(run(ws, t)))
                })
                .collect::<Vec<_>>()
        })
        .await;
        match computed {
            Ok(v) => v.into_iter().filter_map(|(t, a, r)| Some((t, a, r?))).collect(),
            Err(e) => panicked(tasks, &e),
        }
    }
}

/// A job kind as a worker runs it: the library's problem with its wire
/// form, and what a lease's tasks read of the later steps (from the
/// worker's caches or the store).
pub(crate) trait LeaseKind: WireProblem {
    fn later<'a>(
        w: &'a mut Worker,
        store: &'a PolicyStore,
        ctx: &'a Arc<Self>,
        lease: &'a pb::Lease,
        tasks: &'a [(Self::Task, u32)],
    ) -> impl Future<Output = Result<Arc<Self::Later>>> + Send + 'a;
}

/// Cell tasks read `Q_{k+1..K-1}`.
impl LeaseKind for TrainingContext {
    fn later<'a>(
        w: &'a mut Worker,
        store: &'a PolicyStore,
        ctx: &'a Arc<Self>,
        lease: &'a pb::Lease,
        _: &'a [(TaskKey, u32)],
    ) -> impl Future<Output = Result<Arc<Vec<StepQ>>>> + Send + 'a {
        w.later(store, ctx, lease)
    }
}

/// Grid chunks read `V_{k+1}` of their altitudes.
impl LeaseKind for UncoordinatedContext {
    fn later<'a>(
        w: &'a mut Worker,
        store: &'a PolicyStore,
        ctx: &'a Arc<Self>,
        lease: &'a pb::Lease,
        tasks: &'a [(UncoordinatedTask, u32)],
    ) -> impl Future<Output = Result<Arc<NextTables>>> + Send + 'a {
        let mut altitudes: Vec<usize> = tasks.iter().map(|(t, _)| t.altitude).collect();
        altitudes.sort_unstable();
        altitudes.dedup();
        async move { Ok(Arc::new(w.tables(store, ctx, lease, &altitudes).await?)) }
    }
}

/// A lease's outcomes as what to send: a result with its attempt, or a
/// failure (this process's chaos, with the `test-hooks` feature, was
/// applied to them before).
fn outcomes_to_send<K: Copy, R>(
    results: Vec<Outcome<K, R>>,
    id: impl Fn(K) -> TaskId,
) -> Vec<Result<(R, u32), pb::TaskFailure>> {
    let mut out = Vec::with_capacity(results.len());
    for (t, a, r) in results {
        out.push(match r {
            Ok(res) => Ok((res, a)),
            Err((kind, message)) => Err(pb::TaskFailure::new(id(t), a, kind, message)),
        });
    }
    out
}

/// Runs `f` on the worker's rayon pool and awaits it without blocking the
/// runtime: one hand-off to the pool (`spawn_blocking` + `install` took
/// two, 0.2 ms a lease). A panic comes back as its message.
async fn on_pool<T: Send + 'static>(
    pool: &rayon::ThreadPool,
    f: impl FnOnce() -> T + Send + 'static,
) -> Result<T, String> {
    let (tx, rx) = tokio::sync::oneshot::channel();
    pool.spawn(move || {
        let r = std::panic::catch_unwind(std::panic::AssertUnwindSafe(f)).map_err(|p| {
            p.downcast_ref::<&str>()
                .map(|s| s.to_string())
                .or_else(|| p.downcast_ref::<String>().cloned())
                .unwrap_or_else(|| "unknown panic".into())
        });
        let _ = tx.send(r);
    });
    rx.await
        .map_err(|_| "the worker pool dropped the task".to_string())?
}

/// Every task of a lease failed retryably with `msg`.
fn retryable<K: Copy, R>(tasks: &[(K, u32)], msg: &str) -> Vec<Outcome<K, R>> {
    tasks
        .iter()
        .map(|&(t, a)| (t, a, Err((pb::FailureKind::Retryable, msg.to_string()))))
        .collect()
}

/// A panic in a task is a bug in that task's inputs or code:
/// deterministic, bounded by the coordinator.
fn panicked<K: Copy, R>(tasks: &[(K, u32)], e: &str) -> Vec<Outcome<K, R>> {
    tasks
        .iter()
        .map(|&(t, a)| {
            (
                t,
                a,
                Err((pb::FailureKind::Deterministic, format!("task panicked: {e}"))),
            )
        })
        .collect()
}
