//! The one framed binary codec of every Tandem file and blob:
//!
//! ```text
//! magic (8 bytes) | schema (u32 LE) | postcard body | [SHA-256 of all before]
//! ```
//!
//! Each format names its magic and the schemas it reads; a schema either
//! carries the SHA-256 trailer (policy files from schema 3) or not (the
//! uncoordinated formats, and policy schema 2 read as legacy). Decoding
//! checks magic, schema and checksum before the body, and refuses trailing
//! bytes, so a damaged file is an error, never a silently different value.

use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

const HEADER: usize = 12;
const CHECKSUM_LEN: usize = 32;

/// One schema of a format: its number and whether it carries the trailer.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Schema {
    pub number: u32,
    pub checksummed: bool,
}

/// What is wrong with a frame; each format maps it into its own error.
#[derive(Debug, Clone, PartialEq)]
pub(crate) enum CodecError {
    Magic,
    Schema { found: u32 },
    Checksum,
    Decode(String),
}

pub(crate) fn encode<T: Serialize>(magic: &[u8; 8], schema: Schema, v: &T) -> Result<Vec<u8>, CodecError> {
    let mut out = magic.to_vec();
    out.extend_from_slice(&schema.number.to_le_bytes());
    let body = postcard::to_allocvec(v).map_err(|e| CodecError::Decode(e.to_string()))?;
    out.extend_from_slice(&body);
    if schema.checksummed {
        let sum = Sha256::digest(&out);
        out.extend_from_slice(&sum);
    }
    Ok(out)
}

/// Decodes a frame of one of the `readable` schemas.
pub(crate) fn decode<T: for<'de> Deserialize<'de>>(
    magic: &[u8; 8],
    readable: &[Schema],
    bytes: &[u8],
) -> Result<T, CodecError> {
    if bytes.len() < HEADER || &bytes[..8] != magic {
        return Err(CodecError::Magic);
    }
    let found = u32::from_le_bytes([bytes[8], bytes[9], bytes[10], bytes[11]]);
    let schema = readable
        .iter()
        .find(|s| s.number == found)
        .ok_or(CodecError::Schema { found })?;
    let body = if schema.checksummed {
        if bytes.len() < HEADER + CHECKSUM_LEN {
            return Err(CodecError::Decode(format!(
                "{} bytes, shorter than a header and its checksum",
                bytes.len()
            )));
        }
        let (content, sum) = bytes.split_at(bytes.len() - CHECKSUM_LEN);
        if Sha256::digest(content).as_slice() != sum {
            return Err(CodecError::Checksum);
        }
        &content[HEADER..]
    } else {
        &bytes[HEADER..]
    };
    let (v, rest) = postcard::take_from_bytes(body).map_err(|e| CodecError::Decode(postcard_msg(e)))?;
    if !rest.is_empty() {
        return Err(CodecError::Decode(format!("{} trailing bytes", rest.len())));
    }
    Ok(v)
}

/// postcard's message, except for a custom deserialize error (an unknown
/// enum variant), which it reports without words.
pub(crate) fn postcard_msg(e: postcard::Error) -> String {
    match e {
        postcard::Error::SerdeDeCustom => {
            "a field holds a value this build does not know (an unknown enum variant such as the symmetry mode)".into()
        }
        e => e.to_string(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const M: &[u8; 8] = b"TANDEMT\x01";
    const CHECKED: Schema = Schema {
        number: 3,
        checksummed: true,
    };
    const PLAIN: Schema = Schema {
        number: 2,
        checksummed: false,
    };

    #[test]
    fn frames_roundtrip_and_every_damage_is_named() {
        let v = (7u32, vec![1.5f64, -2.0], "x".to_string());
        for s in [CHECKED, PLAIN] {
            let b = encode(M, s, &v).unwrap();
            assert_eq!(
                decode::<(u32, Vec<f64>, String)>(M, &[CHECKED, PLAIN], &b).unwrap(),
                v
            );
            let mut extra = b.clone();
            extra.push(0);
            let e = decode::<(u32, Vec<f64>, String)>(M, &[CHECKED, PLAIN], &extra).unwrap_err();
            assert!(matches!(e, CodecError::Checksum | CodecError::Decode(_)), "{e:?}");
        }
        let b = encode(M, CHECKED, &v).unwrap();
        let mut flipped = b.clone();
        flipped[14] ^= 1;
        assert_eq!(
            decode::<(u32, Vec<f64>, String)>(M, &[CHECKED], &flipped),
            Err(CodecError::Checksum)
        );
        assert_eq!(
            decode::<(u32, Vec<f64>, String)>(b"TANDEMX\x01", &[CHECKED], &b),
            Err(CodecError::Magic)
        );
        assert_eq!(
            decode::<(u32, Vec<f64>, String)>(M, &[PLAIN], &b),
            Err(CodecError::Schema { found: 3 })
        );
        assert!(matches!(
            decode::<(u32, Vec<f64>, String)>(M, &[CHECKED], &b[..20]),
            Err(CodecError::Decode(_) | CodecError::Checksum)
        ));
    }
}
