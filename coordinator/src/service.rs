//! The gRPC face of a [`Job`]: every handler validates what the worker
//! sent, then makes one call on the lease table under the job's lock. No
//! handler does CPU work or I/O while holding the lock.

use crate::job::{with_context, Job, JobInputs, JobState, JobStatus, Phase, StepKind};
use crate::lease::{FailureKind, Grant, LeaseOutcome, TableError};
use std::collections::BTreeSet;
use std::net::SocketAddr;
use std::sync::Arc;
use std::time::Instant;
use tandem::job::problem::BackwardProblem;
use tandem::rmc::training::{TaskKey, TrainingContext};
use tandem::uncoordinated::{UncoordinatedContext, UncoordinatedTask};
use tandem_proto::pb::coordinator_server::{Coordinator, CoordinatorServer};
use tandem_proto::{pb, CheckToken, TaskId, MAX_MESSAGE_BYTES, PROTOCOL_VERSION};
use tonic::transport::{Identity, Server, ServerTlsConfig};
use tonic::{Request, Response, Status};

pub struct CoordinatorService {
    job: Arc<Job>,
}

fn table_err(e: TableError) -> Status {
    match e {
        TableError::UnknownWorker(_) => Status::not_found(e.to_string()),
        TableError::NotYourLease { .. } => Status::permission_denied(e.to_string()),
    }
}

fn over(phase: &Phase) -> Option<pb::Done> {
    match phase {
        Phase::Complete { digest } => Some(pb::Done {
            policy_digest: digest.clone(),
            error: String::new(),
        }),
        Phase::Failed { error } => Some(pb::Done {
            policy_digest: String::new(),
            error: error.clone(),
        }),
        Phase::Starting | Phase::Running => None,
    }
}

/// How long a lease request waits for work before it answers "wait".
const LONG_POLL: std::time::Duration = std::time::Duration::from_millis(500);

impl CoordinatorService {
    /// One look at the lease table: a lease, "done", or `None` (nothing
    /// leasable now).
    fn try_lease(&self, r: &pb::LeaseRequest) -> Result<Option<pb::LeaseReply>, Status> {
        let mut st = self.job.lock();
        if let Some(done) = over(&st.phase) {
            st.told_over.insert(r.worker_id);
            return Ok(Some(pb::LeaseReply {
                outcome: Some(pb::lease_reply::Outcome::Done(done)),
            }));
        }
        let lease = with_context!(&self.job.context, ctx => self.lease_as(&**ctx, &mut st, r)?);
        Ok(lease.map(|l| pb::LeaseReply {
            outcome: Some(pb::lease_reply::Outcome::Lease(l)),
        }))
    }
}

/// What a kind's lease carries besides its tasks: the step inputs its
/// workers fetch.
trait ServeKind: StepKind {
    fn step_inputs(st: &JobState, tasks: &[(Self::Task, u32)], lease: &mut pb::Lease);
}

/// The later steps' `Q` blobs.
impl ServeKind for TrainingContext {
    fn step_inputs(st: &JobState, _: &[(TaskKey, u32)], lease: &mut pb::Lease) {
        lease.later = st
            .later
            .iter()
            .map(|(k, blob)| pb::LaterStep {
                k: *k as u32,
                blob: blob.clone(),
            })
            .collect();
    }
}

/// The next step's value tables, only those of the altitudes the lease
/// touches.
impl ServeKind for UncoordinatedContext {
    fn step_inputs(st: &JobState, tasks: &[(UncoordinatedTask, u32)], lease: &mut pb::Lease) {
        let altitudes: BTreeSet<usize> = tasks.iter().map(|(t, _)| t.altitude).collect();
        lease.next_tables = st
            .next_tables
            .iter()
            .filter(|(a, _, _)| altitudes.contains(a))
            .map(|(a, k, blob)| pb::ValueTableRef {
                altitude: *a as u32,
                k: *k as u32,
                blob: blob.clone(),
            })
            .collect();
    }
}

impl CoordinatorService {
    /// A lease of a kind-`P` job's tasks, capped so its results fit in
    /// one submission; `None`: nothing to lease now.
    fn lease_as<P: ServeKind>(
        &self,
        _: &P,
        st: &mut JobState,
        r: &pb::LeaseRequest,
    ) -> Result<Option<pb::Lease>, Status> {
        let ttl_ms = st.table.config().lease_ttl.as_millis() as u32;
        let max = (r.max_tasks as usize).min(self.job.max_tasks_per_lease);
        let table = P::table(&mut st.table)
            .ok_or_else(|| Status::internal("the job's table and model differ in kind"))?;
        match table.lease(r.worker_id, max, Instant::now()).map_err(table_err)? {
            LeaseOutcome::Granted(g) => {
                let mut lease = wire_lease(&g, ttl_ms, P::task_id);
                P::step_inputs(st, &g.tasks, &mut lease);
                Ok(Some(lease))
            }
            LeaseOutcome::Wait => Ok(None),
        }
    }
}

impl CoordinatorService {
    /// A submission to a job of kind `P`: checked against the lease
    /// holder, validated outside the lock, then one call on the table.
    fn submit_as<P: StepKind>(&self, ctx: &P, r: &pb::SubmitRequest) -> Result<pb::SubmitReply, Status> {
        let now = Instant::now();
        let k = {
            let st = self.job.lock();
            st.table
                .check_holder(r.worker_id, r.lease_id)
                .map_err(table_err)?;
            st.table.step()
        };
        let n_sent = (r.fits.len() + r.chunks.len() + r.failures.len()) as u32;
        // Validate outside the lock; a malformed result voids the lease
        // (its tasks are leased again) and is reported to the worker.
        let validated = k.map(|k| validate(ctx, k, r));
        let mut st = self.job.lock();
        let (results, failures) = match validated {
            Some(Ok(v)) => v,
            Some(Err(status)) => {
                tracing::warn!(worker = r.worker_id, lease = r.lease_id, error = %status.message(), "malformed result rejected");
                st.table
                    .release(r.worker_id, r.lease_id, now)
                    .map_err(table_err)?;
                drop(st);
                self.job.kick_leasers();
                return Err(status);
            }
            // Between steps every lease is stale.
            None => {
                return Ok(pb::SubmitReply {
                    accepted: 0,
                    ignored: n_sent,
                })
            }
        };
        if st.table.step() != k {
            return Ok(pb::SubmitReply {
                accepted: 0,
                ignored: n_sent,
            });
        }
        let n_results = results.len();
        let table = P::table(&mut st.table)
            .ok_or_else(|| Status::internal("the job's table and its results differ in kind"))?;
        let out = table
            .submit(r.worker_id, r.lease_id, results, failures, now)
            .map_err(table_err)?;
        if r.release {
            st.table
                .release(r.worker_id, r.lease_id, now)
                .map_err(table_err)?;
        }
        if let Some(k) = k {
            // Only accepted results count toward throughput.
            let accepted = (out.accepted as usize).min(n_results) as u64;
            self.job.record_done(&mut st, k, accepted);
        }
        drop(st);
        self.job.wake.notify_one();
        // Failures and voided leases put tasks back.
        if !r.failures.is_empty() || r.release {
            self.job.kick_leasers();
        }
        Ok(pb::SubmitReply {
            accepted: out.accepted,
            ignored: out.ignored,
        })
    }
}

#[tonic::async_trait]
impl Coordinator for CoordinatorService {
    async fn register(
        &self,
        req: Request<pb::RegisterRequest>,
    ) -> Result<Response<pb::RegisterReply>, Status> {
        let r = req.into_inner();
        if r.protocol_version != PROTOCOL_VERSION {
            return Err(Status::failed_precondition(format!(
                "protocol version {} is not this coordinator's {PROTOCOL_VERSION}: run matching tandem releases",
                r.protocol_version
            )));
        }
        let name: String = r.name.chars().filter(|c| !c.is_control()).take(128).collect();
        let worker_id = self.job.lock().table.register(&name, r.threads, Instant::now());
        tracing::info!(worker_id, name, threads = r.threads, "worker registered");
        Ok(Response::new(pb::RegisterReply {
            worker_id,
            inputs: Some(wire_inputs(&self.job.inputs)),
            heartbeat_interval_ms: self.job.opts.heartbeat_interval.as_millis() as u32,
        }))
    }

    /// Long-polls: with nothing leasable the request waits up to
    /// [`LONG_POLL`] for a step to start or tasks to come back before it
    /// answers "wait", so workers start a new step at once rather than on
    /// their next retry (200 ms at every step boundary before).
    async fn lease(&self, req: Request<pb::LeaseRequest>) -> Result<Response<pb::LeaseReply>, Status> {
        let r = req.into_inner();
        let deadline = tokio::time::Instant::now() + LONG_POLL;
        loop {
            let notified = self.job.leasable.notified();
            tokio::pin!(notified);
            // Registered before looking, so a kick in between is not lost.
            notified.as_mut().enable();
            if let Some(reply) = self.try_lease(&r)? {
                return Ok(Response::new(reply));
            }
            if tokio::time::Instant::now() >= deadline {
                return Ok(Response::new(pb::LeaseReply {
                    outcome: Some(pb::lease_reply::Outcome::Wait(pb::Wait {
                        retry_after_ms: 10,
                        reason: "no task leasable now".into(),
                    })),
                }));
            }
            let _ = tokio::time::timeout_at(deadline, notified).await;
        }
    }
    async fn heartbeat(
        &self,
        req: Request<pb::HeartbeatRequest>,
    ) -> Result<Response<pb::HeartbeatReply>, Status> {
        let r = req.into_inner();
        let mut st = self.job.lock();
        let lost = st
            .table
            .heartbeat(r.worker_id, &r.lease_ids, Instant::now())
            .map_err(table_err)?;
        let job_over = over(&st.phase).is_some();
        if job_over {
            st.told_over.insert(r.worker_id);
        }
        Ok(Response::new(pb::HeartbeatReply {
            lost_lease_ids: lost,
            job_over,
        }))
    }

    async fn submit(&self, req: Request<pb::SubmitRequest>) -> Result<Response<pb::SubmitReply>, Status> {
        let r = req.into_inner();
        let reply = with_context!(&self.job.context, ctx => self.submit_as(&**ctx, &r)?);
        Ok(Response::new(reply))
    }

    async fn status(&self, _req: Request<pb::StatusRequest>) -> Result<Response<pb::StatusReply>, Status> {
        Ok(Response::new(wire_status(self.job.status())))
    }
}

/// The job inputs as registration sends them.
fn wire_inputs(i: &JobInputs) -> pb::JobInputs {
    pb::JobInputs {
        job: i.job.clone(),
        store_url: i.store_url.clone(),
        config_blob: i.config_blob.clone(),
        roll_library_blob: i.roll_library_blob.clone(),
        roll_library_hash: i.roll_library_hash.clone(),
        kind: pb::JobKind::from(i.kind) as i32,
    }
}

/// The job's status as the Status RPC answers it.
fn wire_status(s: JobStatus) -> pb::StatusReply {
    let (policy_digest, error) = match s.phase {
        Phase::Complete { digest } => (digest, String::new()),
        Phase::Failed { error } => (String::new(), error),
        Phase::Starting | Phase::Running => (String::new(), String::new()),
    };
    pb::StatusReply {
        job: s.job,
        state: s.state.into(),
        horizon: s.horizon as u32,
        step: s.step as u32,
        steps_done: s.steps_done as u32,
        step_tasks: s.step_tasks,
        tasks_done: s.tasks_done,
        tasks_leased: s.tasks_leased,
        tasks_pending: s.tasks_pending,
        workers: s
            .workers
            .into_iter()
            .map(|w| pb::WorkerInfo {
                worker_id: w.id,
                name: w.name,
                threads: w.threads,
                leases: w.leases as u32,
                tasks_done: w.tasks_done,
                last_seen_ms_ago: w.last_seen.as_millis() as u64,
            })
            .collect(),
        transitions_per_s: s.transitions_per_s,
        eta_s: s.eta_s.unwrap_or(-1.0),
        policy_digest,
        error,
        retries: s.retries,
        kind: s.kind.to_string(),
        no_workers_s: s.no_workers.map_or(0, |d| d.as_secs()),
    }
}

/// A granted lease on the wire, without the kind-specific fields.
fn wire_lease<K: Copy>(g: &Grant<K>, ttl_ms: u32, id: impl Fn(K) -> TaskId) -> pb::Lease {
    pb::Lease {
        lease_id: g.lease_id,
        ttl_ms,
        k: g.k as u32,
        tasks: g
            .tasks
            .iter()
            .map(|&(key, attempt)| pb::Task::new(id(key), attempt))
            .collect(),
        ..pb::Lease::default()
    }
}

type Failures<K> = Vec<(K, u32, FailureKind, String)>;
/// A submission's results with their attempts.
type Results<K, R> = Vec<(K, u32, R)>;
/// A submission checked against the job's kind and step.
type Validated<P> = (
    Results<<P as BackwardProblem>::Task, <P as BackwardProblem>::Result>,
    Failures<<P as BackwardProblem>::Task>,
);

fn malformed(e: impl std::fmt::Display) -> Status {
    Status::invalid_argument(format!("malformed result: {e}"))
}

fn failure_kind(kind: i32) -> Result<FailureKind, Status> {
    match pb::FailureKind::try_from(kind) {
        Ok(pb::FailureKind::Retryable) => Ok(FailureKind::Retryable),
        Ok(pb::FailureKind::Deterministic) => Ok(FailureKind::Deterministic),
        _ => Err(Status::invalid_argument(format!(
            "failures.kind: unknown kind {kind}"
        ))),
    }
}

/// A submission's results and failures, checked against the job's kind
/// and step.
fn validate<P: StepKind>(ctx: &P, k: usize, r: &pb::SubmitRequest) -> Result<Validated<P>, Status> {
    let results = P::records(r)?
        .into_iter()
        .map(|(rec, attempt)| {
            let (task, result) = ctx.check(k, rec).map_err(malformed)?;
            Ok((task, attempt, result))
        })
        .collect::<Result<_, Status>>()?;
    let failures = r
        .failures
        .iter()
        .map(|f| {
            let message = f.message.chars().take(2000).collect();
            Ok((
                P::task(f.task_id(), "failures.id")?,
                f.attempt,
                failure_kind(f.kind)?,
                message,
            ))
        })
        .collect::<Result<_, Status>>()?;
    Ok((results, failures))
}

/// TLS material for the coordinator (PEM files).
pub struct TlsFiles {
    pub cert: Vec<u8>,
    pub key: Vec<u8>,
}

/// The gRPC server, with TLS when given. Built before anything is
/// announced: tonic parses the PEM pair here, so a bad certificate or key
/// fails the command instead of a server task that dies after
/// "listening".
pub fn server(tls: Option<&TlsFiles>) -> anyhow::Result<Server> {
    tandem_proto::install_crypto();
    let builder = Server::builder();
    match tls {
        Some(t) => builder
            .tls_config(ServerTlsConfig::new().identity(Identity::from_pem(&t.cert, &t.key)))
            .map_err(|e| {
                use std::error::Error;
                let cause = e.source().map(|s| format!(": {s}")).unwrap_or_default();
                anyhow::anyhow!("--tls-cert/--tls-key: not a usable PEM certificate and private key{cause}")
            }),
        None => Ok(builder),
    }
}

/// Serves `job` with `server` (from [`server`]) on an already bound
/// listener until `shutdown` resolves.
pub async fn serve(
    job: Arc<Job>,
    listener: tokio::net::TcpListener,
    token: &str,
    mut server: Server,
    shutdown: impl std::future::Future<Output = ()> + Send + 'static,
) -> anyhow::Result<()> {
    let svc = tonic::service::interceptor::InterceptedService::new(
        CoordinatorServer::new(CoordinatorService { job })
            .max_decoding_message_size(MAX_MESSAGE_BYTES)
            .max_encoding_message_size(MAX_MESSAGE_BYTES),
        CheckToken::new(token),
    );
    // Without TCP_NODELAY, a reply that leaves in two segments waits for
    // the peer's delayed ACK (40 ms on Linux): measured, that turned every
    // lease of the horizon's first step (whose reply names the most later
    // steps) into a 41 ms stall and left the workers idle 70% of the time.
    let incoming =
        tokio_stream::StreamExt::map(tokio_stream::wrappers::TcpListenerStream::new(listener), |conn| {
            conn.and_then(|s| {
                s.set_nodelay(true)?;
                Ok(s)
            })
        });
    server
        .add_service(svc)
        .serve_with_incoming_shutdown(incoming, shutdown)
        .await?;
    Ok(())
}

/// Binds `addr` (port 0 picks a free port) and reports the bound address.
pub async fn bind(addr: &str) -> anyhow::Result<(tokio::net::TcpListener, SocketAddr)> {
    let l = tokio::net::TcpListener::bind(addr)
        .await
        .map_err(|e| anyhow::anyhow!("--listen {addr}: cannot bind: {e}"))?;
    let a = l.local_addr()?;
    Ok((l, a))
}
