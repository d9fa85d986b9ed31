//! Tandem's coordinator <-> worker protocol: the code generated from
//! `tandem.proto`, the protocol version, the shared-token check, and the
//! conversions between wire messages and the library's types. Conversions
//! from the wire are fallible: a message from the network is input.

pub mod pb {
    tonic::include_proto!("tandem.v1");
}

use tandem::training::{FitRecord, TaskKey};
use tonic::metadata::MetadataValue;
use tonic::{Request, Status};

/// Bumped on every incompatible change of `tandem.proto` or of the task
/// contract (what a task computes from its key and inputs).
pub const PROTOCOL_VERSION: u32 = 1;

/// Largest message either side decodes (a lease's results are ~1 KiB per
/// task; this bounds what a misbehaving peer can make us allocate).
pub const MAX_MESSAGE_BYTES: usize = 8 << 20;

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
}
