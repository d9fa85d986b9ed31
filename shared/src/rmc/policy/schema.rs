//! The framing every policy blob shares: the schema numbers a build
//! writes and reads, the error type, and the encode/decode wrappers over
//! `store::codec` (with schema 4's decoupled-value tables). Below the file
//! types and the `Q` tables, which all report a [`PolicyError`].

use crate::decoupled::DecoupledValues;
use crate::store::codec::{self, CodecError, Schema};
use serde::{Deserialize, Serialize};
use std::sync::Arc;

/// Version of the policy file schema; bump on any incompatible change
/// (2: the config is embedded as TOML text, so new config fields stay
/// readable; 3: a SHA-256 of everything before it ends the file, so a
/// flipped bit anywhere is refused on load, not flown).
pub const POLICY_SCHEMA: u32 = 3;
/// The last schema without the checksum trailer: still read (files and
/// stores written before it), unchecked beyond decoding and validation.
pub const LEGACY_SCHEMA: u32 = 2;
/// Schema 3 followed by the decoupled-value tables of `Q_0` (SPEC 6.1):
/// written only by policies that use them, so every other policy file
/// keeps its schema-3 bytes.
const DECOUPLED_SCHEMA: Schema = Schema {
    number: 4,
    checksummed: true,
};

/// A policy problem: format, version, or content.
#[derive(Debug, thiserror::Error)]
pub enum PolicyError {
    #[error("not a tandem policy file (bad magic header)")]
    Magic,
    #[error("policy schema {found} is not supported (this build reads schema {POLICY_SCHEMA})")]
    Schema { found: u32 },
    #[error("policy file is truncated or corrupt: {0}")]
    Decode(String),
    #[error("policy file is corrupt: its SHA-256 checksum does not match its content")]
    Checksum,
    #[error("policy content is invalid: {0}")]
    Invalid(String),
    /// A policy file that could not be read whole within its limit.
    #[error("policy file {path}: {source}")]
    Read {
        path: String,
        #[source]
        source: crate::num::bounded::BoundedError,
    },
    /// A schema-2 file read without `accept_unchecked`: nothing would
    /// notice a flipped bit in it, so loading one is a deliberate choice.
    #[error("policy file {path} is schema {LEGACY_SCHEMA}, which has no checksum: a damaged copy would load and fly unnoticed. Export it again with this build (`tandem policy export`), or accept it as it is with --accept-unchecked-policy (Python: accept_unchecked=True)")]
    Unchecked { path: String },
}

/// The schemas a policy file is read in: 3 (checksummed) and legacy 2.
const READABLE: [Schema; 2] = [
    Schema {
        number: POLICY_SCHEMA,
        checksummed: true,
    },
    Schema {
        number: LEGACY_SCHEMA,
        checksummed: false,
    },
];

impl From<CodecError> for PolicyError {
    fn from(e: CodecError) -> Self {
        match e {
            CodecError::Magic => PolicyError::Magic,
            CodecError::Schema { found } => PolicyError::Schema { found },
            CodecError::Checksum => PolicyError::Checksum,
            CodecError::Decode(m) => PolicyError::Decode(m),
        }
    }
}

pub(crate) fn encode<T: Serialize>(magic: &[u8; 8], v: &T) -> Result<Vec<u8>, PolicyError> {
    Ok(codec::encode(magic, READABLE[0], v)?)
}

pub(crate) fn decode<T: for<'de> Deserialize<'de>>(magic: &[u8; 8], bytes: &[u8]) -> Result<T, PolicyError> {
    Ok(codec::decode(magic, &READABLE, bytes)?)
}

/// A policy file's body with its decoupled-value tables, if any: schema 4
/// is the schema-3 body followed by the tables.
pub(super) fn encode_policy<T: Serialize>(
    magic: &[u8; 8],
    v: &T,
    decoupled: Option<&DecoupledValues>,
) -> Result<Vec<u8>, PolicyError> {
    match decoupled {
        None => encode(magic, v),
        Some(d) => Ok(codec::encode(magic, DECOUPLED_SCHEMA, &(v, d))?),
    }
}

pub(super) fn decode_policy<T: for<'de> Deserialize<'de>>(
    magic: &[u8; 8],
    bytes: &[u8],
) -> Result<(T, Option<Arc<DecoupledValues>>), PolicyError> {
    match codec::decode::<T>(magic, &READABLE, bytes) {
        Ok(v) => Ok((v, None)),
        Err(CodecError::Schema { found }) if found == DECOUPLED_SCHEMA.number => {
            let (v, d): (T, DecoupledValues) = codec::decode(magic, &[DECOUPLED_SCHEMA], bytes)?;
            Ok((v, Some(Arc::new(d))))
        }
        Err(e) => Err(e.into()),
    }
}
