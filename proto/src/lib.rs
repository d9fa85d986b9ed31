//! Tandem's coordinator <-> worker protocol: the code generated from
//! `tandem.proto`, the protocol version, the shared-token check, and the
//! conversions between wire messages and the library's types. Conversions
//! from the wire are fallible: a message from the network is input.

pub mod pb {
    tonic::include_proto!("tandem.v1");
}

use tandem::job::problem::BackwardProblem;
use tandem::rmc::training::{FitRecord, TaskKey, TrainingContext};
use tandem::store::JobKind;
use tandem::uncoordinated::{ChunkResult, UncoordinatedContext, UncoordinatedTask};
use tonic::metadata::MetadataValue;
use tonic::{Request, Status};

/// Bumped on every incompatible change of `tandem.proto` or of the task
/// contract (what a task computes from its key and inputs).
/// (2: job kinds, chunk tasks and results of the uncoordinated baseline.)
pub const PROTOCOL_VERSION: u32 = 2;

/// Largest message either side decodes (a lease's results are ~1 KiB per
/// task; this bounds what a misbehaving peer can make us allocate).
pub const MAX_MESSAGE_BYTES: usize = 8 << 20;

/// Most chunk-result bytes (values and actions) one lease may produce, and
/// one submission may carry: half the message limit leaves room for the
/// framing of many small results.
pub const MAX_RESULT_BYTES: usize = 4 << 20;

/// Largest PEM file (certificate, key, CA bundle) read, bytes: a CA
/// bundle is about 200 KB, so `/dev/zero` or a wrong path fails at once.
pub const MAX_PEM_BYTES: u64 = 1 << 20;

/// Selects rustls's crypto provider for the process. Two providers are
/// compiled in (object_store brings aws-lc-rs, other crates ring), and
/// rustls refuses to guess; call before any TLS use. Idempotent.
pub fn install_crypto() {
    let _ = rustls::crypto::aws_lc_rs::default_provider().install_default();
}

/// Environment variable holding the job's shared token.
pub const TOKEN_ENV: &str = "TANDEM_TOKEN";

/// Server side: rejects calls without `authorization: Bearer <token>`.
#[derive(Clone)]
pub struct CheckToken {
    expected: Vec<u8>,
}

impl CheckToken {
    pub fn new(token: &str) -> Self {
        CheckToken {
            expected: format!("Bearer {token}").into_bytes(),
        }
    }
}

/// Comparison time independent of where the first difference is.
fn same(a: &[u8], b: &[u8]) -> bool {
    a.len() == b.len() && a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

impl tonic::service::Interceptor for CheckToken {
    fn call(&mut self, req: Request<()>) -> Result<Request<()>, Status> {
        match req.metadata().get("authorization") {
            Some(v) if same(v.as_bytes(), &self.expected) => Ok(req),
            Some(_) => Err(Status::unauthenticated("wrong job token")),
            None => Err(Status::unauthenticated(
                "missing job token (set TANDEM_TOKEN to the coordinator's token)",
            )),
        }
    }
}

/// Client side: adds the token to every call.
#[derive(Clone)]
pub struct AddToken {
    value: MetadataValue<tonic::metadata::Ascii>,
}

impl AddToken {
    pub fn new(token: &str) -> Result<Self, ConvertError> {
        let value = format!("Bearer {token}")
            .parse()
            .map_err(|_| ConvertError::new("token", "must be printable ASCII"))?;
        Ok(AddToken { value })
    }
}

impl tonic::service::Interceptor for AddToken {
    fn call(&mut self, mut req: Request<()>) -> Result<Request<()>, Status> {
        req.metadata_mut().insert("authorization", self.value.clone());
        Ok(req)
    }
}

/// A coordinator client that sends the job token with every call.
pub type Client = pb::coordinator_client::CoordinatorClient<
    tonic::service::interceptor::InterceptedService<tonic::transport::Channel, AddToken>,
>;

/// A coordinator client could not be set up or could not connect.
#[derive(Debug, thiserror::Error)]
pub enum ConnectError {
    #[error("--coordinator {url}: not a valid URL: {source}")]
    Url {
        url: String,
        source: tonic::transport::Error,
    },
    #[error("TLS configuration: {0}")]
    Tls(tonic::transport::Error),
    #[error("--coordinator {url}: cannot connect: {source}")]
    Connect {
        url: String,
        source: tonic::transport::Error,
    },
    #[error(transparent)]
    Token(#[from] ConvertError),
}

/// Connects to the coordinator at `url` (TLS for `https://`, trusting the
/// PEM `ca` if given) with `token` on every call and the protocol's
/// message size limits: the one client setup of workers and `status`.
pub async fn connect(url: &str, ca: Option<&[u8]>, token: &str) -> Result<Client, ConnectError> {
    use tonic::transport::{Certificate, ClientTlsConfig, Endpoint};
    let add = AddToken::new(token)?;
    let mut ep = Endpoint::from_shared(url.to_string())
        .map_err(|source| ConnectError::Url {
            url: url.to_string(),
            source,
        })?
        .connect_timeout(std::time::Duration::from_secs(5))
        .tcp_nodelay(true);
    if url.starts_with("https://") {
        let mut tls = ClientTlsConfig::new();
        if let Some(pem) = ca {
            tls = tls.ca_certificate(Certificate::from_pem(pem));
        }
        ep = ep.tls_config(tls).map_err(ConnectError::Tls)?;
    }
    let channel = ep.connect().await.map_err(|source| ConnectError::Connect {
        url: url.to_string(),
        source,
    })?;
    Ok(
        pb::coordinator_client::CoordinatorClient::with_interceptor(channel, add)
            .max_decoding_message_size(MAX_MESSAGE_BYTES)
            .max_encoding_message_size(MAX_MESSAGE_BYTES),
    )
}

/// Whether an error from a call says the server is no gRPC server: an
/// HTTP/1 server (the HTTP/2 preface answered with an HTTP/1 response),
/// or an HTTP/2 one answering without a gRPC status (a web server or a
/// proxy on the port). Retrying cannot help, so callers fail at once,
/// naming the URL.
pub fn not_grpc(error_text: &str) -> bool {
    const SIGNS: [&str; 5] = [
        "frame with invalid size",
        "grpc-status header missing",
        "invalid HTTP version",
        "HTTP/1",
        "protocol error: http2",
    ];
    SIGNS.iter().any(|s| error_text.contains(s))
}

/// The message for [`not_grpc`]: what is at `url`, and what to check.
pub fn not_grpc_message(url: &str, error_text: &str) -> String {
    format!(
        "--coordinator {url}: the server there does not speak gRPC, so it is not a Tandem coordinator (check the host, port and scheme, http:// or https://): {error_text}"
    )
}

/// A wire message that does not convert.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{field}: {msg}")]
pub struct ConvertError {
    pub field: &'static str,
    pub msg: String,
}

impl ConvertError {
    pub fn new(field: &'static str, msg: impl Into<String>) -> Self {
        ConvertError {
            field,
            msg: msg.into(),
        }
    }
}

impl From<ConvertError> for Status {
    fn from(e: ConvertError) -> Status {
        Status::invalid_argument(e.to_string())
    }
}

impl From<TaskKey> for pb::TaskKey {
    fn from(t: TaskKey) -> Self {
        pb::TaskKey {
            k: t.k as u32,
            roll_pair: t.roll_pair as u32,
            slot: t.slot as u32,
            cell: t.cell,
        }
    }
}

impl From<pb::TaskKey> for TaskKey {
    fn from(t: pb::TaskKey) -> Self {
        TaskKey {
            k: t.k as usize,
            roll_pair: t.roll_pair as usize,
            slot: t.slot as usize,
            cell: t.cell,
        }
    }
}

/// The key of a message field that must be present.
pub fn required_key(key: Option<pb::TaskKey>, field: &'static str) -> Result<TaskKey, ConvertError> {
    key.map(TaskKey::from)
        .ok_or_else(|| ConvertError::new(field, "missing task key"))
}

impl From<JobKind> for pb::JobKind {
    fn from(k: JobKind) -> Self {
        match k {
            JobKind::Coordinated => pb::JobKind::Coordinated,
            JobKind::Uncoordinated => pb::JobKind::Uncoordinated,
        }
    }
}

impl pb::JobInputs {
    /// The job kind; an unknown value is an error naming the field.
    pub fn job_kind(&self) -> Result<JobKind, ConvertError> {
        match pb::JobKind::try_from(self.kind) {
            Ok(pb::JobKind::Coordinated) => Ok(JobKind::Coordinated),
            Ok(pb::JobKind::Uncoordinated) => Ok(JobKind::Uncoordinated),
            Err(_) => Err(ConvertError::new(
                "inputs.kind",
                format!("unknown job kind {}", self.kind),
            )),
        }
    }
}

impl From<UncoordinatedTask> for pb::ChunkKey {
    fn from(t: UncoordinatedTask) -> Self {
        pb::ChunkKey {
            altitude: t.altitude as u32,
            k: t.k as u32,
            chunk: t.chunk,
        }
    }
}

impl From<pb::ChunkKey> for UncoordinatedTask {
    fn from(t: pb::ChunkKey) -> Self {
        UncoordinatedTask {
            altitude: t.altitude as usize,
            k: t.k as usize,
            chunk: t.chunk,
        }
    }
}

/// The chunk key of a message field that must be present.
pub fn required_chunk(
    key: Option<pb::ChunkKey>,
    field: &'static str,
) -> Result<UncoordinatedTask, ConvertError> {
    key.map(UncoordinatedTask::from)
        .ok_or_else(|| ConvertError::new(field, "missing chunk key"))
}

/// What a task is, on either side of the wire's `id` oneofs (`Task.id`,
/// `TaskFailure.id`): one type, so the kind is matched where a message is
/// read, not field by field.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TaskId {
    Cell(TaskKey),
    Chunk(UncoordinatedTask),
}

impl TaskId {
    /// The cell task a coordinated job's message must name.
    pub fn cell(id: Option<TaskId>, field: &'static str) -> Result<TaskKey, ConvertError> {
        match id {
            Some(TaskId::Cell(k)) => Ok(k),
            Some(TaskId::Chunk(_)) => Err(ConvertError::new(
                field,
                "a grid chunk where a cell task is expected",
            )),
            None => Err(ConvertError::new(field, "missing task key")),
        }
    }

    /// The grid chunk an uncoordinated job's message must name.
    pub fn chunk(id: Option<TaskId>, field: &'static str) -> Result<UncoordinatedTask, ConvertError> {
        match id {
            Some(TaskId::Chunk(c)) => Ok(c),
            Some(TaskId::Cell(_)) => Err(ConvertError::new(
                field,
                "a cell task where a grid chunk is expected",
            )),
            None => Err(ConvertError::new(field, "missing chunk key")),
        }
    }
}

/// The generated `id` oneof of a message (`pb::task::Id`,
/// `pb::task_failure::Id`) to and from [`TaskId`].
macro_rules! wire_task_id {
    ($msg:ident) => {
        impl From<TaskId> for pb::$msg::Id {
            fn from(t: TaskId) -> Self {
                match t {
                    TaskId::Cell(k) => pb::$msg::Id::Key(k.into()),
                    TaskId::Chunk(c) => pb::$msg::Id::Chunk(c.into()),
                }
            }
        }

        impl From<pb::$msg::Id> for TaskId {
            fn from(w: pb::$msg::Id) -> Self {
                match w {
                    pb::$msg::Id::Key(k) => TaskId::Cell(k.into()),
                    pb::$msg::Id::Chunk(c) => TaskId::Chunk(c.into()),
                }
            }
        }
    };
}
wire_task_id!(task);
wire_task_id!(task_failure);

impl pb::Task {
    pub fn new(id: TaskId, attempt: u32) -> Self {
        pb::Task {
            id: Some(id.into()),
            attempt,
        }
    }

    pub fn task_id(&self) -> Option<TaskId> {
        self.id.map(TaskId::from)
    }
}

impl pb::TaskFailure {
    pub fn new(id: TaskId, attempt: u32, kind: pb::FailureKind, message: String) -> Self {
        pb::TaskFailure {
            id: Some(id.into()),
            attempt,
            kind: kind as i32,
            message,
        }
    }

    pub fn task_id(&self) -> Option<TaskId> {
        self.id.map(TaskId::from)
    }
}

impl pb::ChunkResult {
    pub fn from_result(r: &ChunkResult, attempt: u32) -> Self {
        pb::ChunkResult {
            key: Some(r.task.into()),
            attempt,
            values: r.values.iter().flat_map(|v| v.to_le_bytes()).collect(),
            actions: r.actions.clone(),
        }
    }

    /// Bytes of the payload (what `MAX_RESULT_BYTES` bounds).
    pub fn payload_bytes(&self) -> usize {
        self.values.len() + self.actions.len()
    }

    /// The result and attempt; the result still needs
    /// `UncoordinatedContext::check_result` (task of the step, lengths,
    /// finite values, allowed actions).
    pub fn to_result(&self) -> Result<(ChunkResult, u32), ConvertError> {
        let task = required_chunk(self.key, "chunks.key")?;
        if self.values.len() % 4 != 0 {
            return Err(ConvertError::new(
                "chunks.values",
                format!("{} bytes is not a whole number of f32", self.values.len()),
            ));
        }
        let values = self
            .values
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect();
        Ok((
            ChunkResult {
                task,
                values,
                actions: self.actions.clone(),
            },
            self.attempt,
        ))
    }
}

impl pb::CellFit {
    pub fn from_record(r: &FitRecord, attempt: u32) -> Self {
        pb::CellFit {
            key: Some(r.key.into()),
            attempt,
            coefficients: r.coef.clone(),
            r2: r.r2,
            nnz: r.nnz,
            resid_sd: r.resid_sd,
            iterations: r.iterations,
        }
    }

    /// The record and attempt; the record still needs
    /// `FitRecord::to_fit` (dimensions, finiteness, task of the step).
    pub fn to_record(&self) -> Result<(FitRecord, u32), ConvertError> {
        let key = required_key(self.key, "fits.key")?;
        Ok((
            FitRecord {
                key,
                coef: self.coefficients.clone(),
                r2: self.r2,
                nnz: self.nnz,
                resid_sd: self.resid_sd,
                iterations: self.iterations,
            },
            self.attempt,
        ))
    }
}

/// The wire side of a job kind ([`BackwardProblem`]): how its tasks are
/// named in the `id` oneofs and where its records travel in a submission.
/// The worker and the service are written once over it.
pub trait WireProblem: BackwardProblem {
    fn task_id(task: Self::Task) -> TaskId;
    /// The task a message's id names, refused (by field name) if it is the
    /// other kind's.
    fn task(id: Option<TaskId>, field: &'static str) -> Result<Self::Task, ConvertError>;
    /// This kind's records in a submission with their attempts; the other
    /// kind's result field must be empty.
    fn records(r: &pb::SubmitRequest) -> Result<Vec<(Self::Record, u32)>, ConvertError>;
    /// A record's payload bytes on the wire (what `MAX_RESULT_BYTES`
    /// bounds).
    fn payload_bytes(record: &Self::Record) -> usize;
    /// The largest record's payload bytes in this job: what caps the
    /// tasks of one lease.
    fn max_payload_bytes(&self) -> usize;
    fn push(req: &mut pb::SubmitRequest, record: &Self::Record, attempt: u32);
}

impl WireProblem for TrainingContext {
    fn task_id(task: TaskKey) -> TaskId {
        TaskId::Cell(task)
    }
    fn task(id: Option<TaskId>, field: &'static str) -> Result<TaskKey, ConvertError> {
        TaskId::cell(id, field)
    }
    fn records(r: &pb::SubmitRequest) -> Result<Vec<(FitRecord, u32)>, ConvertError> {
        if !r.chunks.is_empty() {
            return Err(ConvertError::new(
                "chunks",
                "this is a coordinated job; its results are cell fits",
            ));
        }
        r.fits.iter().map(pb::CellFit::to_record).collect()
    }
    fn payload_bytes(record: &FitRecord) -> usize {
        8 * record.coef.len()
    }
    fn max_payload_bytes(&self) -> usize {
        8 * self.n_terms()
    }
    fn push(req: &mut pb::SubmitRequest, record: &FitRecord, attempt: u32) {
        req.fits.push(pb::CellFit::from_record(record, attempt));
    }
}

impl WireProblem for UncoordinatedContext {
    fn task_id(task: UncoordinatedTask) -> TaskId {
        TaskId::Chunk(task)
    }
    fn task(id: Option<TaskId>, field: &'static str) -> Result<UncoordinatedTask, ConvertError> {
        TaskId::chunk(id, field)
    }
    fn records(r: &pb::SubmitRequest) -> Result<Vec<(ChunkResult, u32)>, ConvertError> {
        if !r.fits.is_empty() {
            return Err(ConvertError::new(
                "fits",
                "this is an uncoordinated job; its results are chunk results",
            ));
        }
        r.chunks.iter().map(pb::ChunkResult::to_result).collect()
    }
    fn payload_bytes(record: &ChunkResult) -> usize {
        4 * record.values.len() + record.actions.len()
    }
    fn max_payload_bytes(&self) -> usize {
        self.max_chunk_bytes()
    }
    fn push(req: &mut pb::SubmitRequest, record: &ChunkResult, attempt: u32) {
        req.chunks.push(pb::ChunkResult::from_result(record, attempt));
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tonic::service::Interceptor;

    #[test]
    fn token_check_accepts_only_the_right_token() {
        let mut check = CheckToken::new("s3cret");
        let mut add = AddToken::new("s3cret").unwrap();
        let ok = add.call(Request::new(())).unwrap();
        assert!(check.call(ok).is_ok());
        let bad = AddToken::new("wrong").unwrap().call(Request::new(())).unwrap();
        assert_eq!(check.call(bad).unwrap_err().code(), tonic::Code::Unauthenticated);
        assert_eq!(
            check.call(Request::new(())).unwrap_err().code(),
            tonic::Code::Unauthenticated
        );
        assert!(AddToken::new("bad\ntoken").is_err());
    }

    #[test]
    fn fit_roundtrip() {
        let r = FitRecord {
            key: TaskKey {
                k: 2,
                roll_pair: 3,
                slot: 4,
                cell: 5,
            },
            coef: vec![0.5; 36],
            r2: 0.9,
            nnz: 7,
            resid_sd: 2.0,
            iterations: 4,
        };
        let (back, attempt) = pb::CellFit::from_record(&r, 3).to_record().unwrap();
        assert_eq!((back, attempt), (r, 3));
        let missing = pb::CellFit::default().to_record().unwrap_err();
        assert_eq!(missing.field, "fits.key");
    }

    #[test]
    fn chunk_result_roundtrip() {
        let r = ChunkResult {
            task: UncoordinatedTask {
                altitude: 1,
                k: 2,
                chunk: 3,
            },
            values: vec![1.5, -0.0, 3e5],
            actions: vec![0, 2, 1],
        };
        let wire = pb::ChunkResult::from_result(&r, 4);
        assert_eq!(wire.payload_bytes(), 15);
        let (back, attempt) = wire.to_result().unwrap();
        assert_eq!((back, attempt), (r, 4));
        let mut odd = wire.clone();
        odd.values.pop();
        assert_eq!(odd.to_result().unwrap_err().field, "chunks.values");
        let missing = pb::ChunkResult::default().to_result().unwrap_err();
        assert_eq!(missing.field, "chunks.key");
        let mut inputs = pb::JobInputs::default();
        assert_eq!(inputs.job_kind().unwrap(), JobKind::Coordinated);
        inputs.kind = pb::JobKind::from(JobKind::Uncoordinated) as i32;
        assert_eq!(inputs.job_kind().unwrap(), JobKind::Uncoordinated);
        inputs.kind = 7;
        assert_eq!(inputs.job_kind().unwrap_err().field, "inputs.kind");
    }
}
