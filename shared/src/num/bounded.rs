//! Reading a user's file with a size limit: the one way config files, roll
//! libraries and policy files are read. A regular file's length is checked
//! before a byte is read (a 3 GB sparse file fails at once); anything else
//! (`/dev/zero`, a FIFO) is read only to `limit + 1` bytes, so it stops
//! too. At the bottom of the layers so every reader can use it.

use std::fs::File;
use std::io::Read;
use std::path::Path;

/// Why a bounded read failed.
#[derive(Debug, thiserror::Error)]
pub enum BoundedError {
    #[error("{0}")]
    Io(#[from] std::io::Error),
    /// `size`: the regular file's length, `None` for a stream that went on
    /// past the limit.
    #[error("{}, over the limit of {limit} bytes ({})", size_text(*size, *limit), mib(*limit))]
    TooLarge { size: Option<u64>, limit: u64 },
}

fn size_text(size: Option<u64>, limit: u64) -> String {
    match size {
        Some(n) => format!("file is {n} bytes"),
        None => format!("more than {limit} bytes (not a regular file)"),
    }
}

/// A limit as people read it: `64 MiB`, or bytes below 1 MiB.
pub fn mib(limit: u64) -> String {
    if limit >= 1 << 20 {
        format!("{} MiB", limit as f64 / (1u64 << 20) as f64)
    } else {
        format!("{limit} bytes")
    }
}

/// An open file whose reads together stop one byte past `limit`.
pub struct BoundedFile {
    reader: std::io::Take<File>,
    limit: u64,
}

/// Opens `path` for a read of at most `limit` bytes; a regular file
/// longer than that is refused here, before anything is read.
pub fn open(path: &Path, limit: u64) -> Result<BoundedFile, BoundedError> {
    let file = File::open(path)?;
    let meta = file.metadata()?;
    if meta.is_file() && meta.len() > limit {
        return Err(BoundedError::TooLarge {
            size: Some(meta.len()),
            limit,
        });
    }
    Ok(BoundedFile {
        reader: file.take(limit.saturating_add(1)),
        limit,
    })
}

impl BoundedFile {
    /// Up to `n` bytes from the start (fewer only at the end of the file):
    /// a header, checked before the rest is read.
    pub fn read_prefix(&mut self, n: usize) -> Result<Vec<u8>, BoundedError> {
        let mut head = Vec::with_capacity(n);
        (&mut self.reader).take(n as u64).read_to_end(&mut head)?;
        Ok(head)
    }

    /// The rest of the file after `prefix` (what [`read_prefix`](Self::read_prefix)
    /// returned, or empty): the whole content, refused past the limit.
    pub fn read_rest(mut self, mut prefix: Vec<u8>) -> Result<Vec<u8>, BoundedError> {
        self.reader.read_to_end(&mut prefix)?;
        if prefix.len() as u64 > self.limit {
            return Err(BoundedError::TooLarge {
                size: None,
                limit: self.limit,
            });
        }
        Ok(prefix)
    }
}

/// The whole of `path`, at most `limit` bytes.
pub fn read(path: &Path, limit: u64) -> Result<Vec<u8>, BoundedError> {
    open(path, limit)?.read_rest(Vec::new())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_kind_of_file_stops_at_the_limit() {
        let dir = tempfile::tempdir().unwrap();
        let sparse = dir.path().join("sparse");
        File::create(&sparse).unwrap().set_len(3 << 30).unwrap();
        let e = read(&sparse, 1000).unwrap_err();
        assert!(
            matches!(e, BoundedError::TooLarge { size: Some(n), .. } if n == 3 << 30),
            "{e}"
        );
        // A device reports no size: the read itself stops.
        let e = read(Path::new("/dev/zero"), 1000).unwrap_err().to_string();
        assert!(
            e.contains("more than 1000 bytes") && e.contains("not a regular file"),
            "{e}"
        );
        let ok = dir.path().join("ok");
        std::fs::write(&ok, b"0123456789").unwrap();
        assert_eq!(read(&ok, 10).unwrap(), b"0123456789");
        let mut f = open(&ok, 10).unwrap();
        let head = f.read_prefix(4).unwrap();
        assert_eq!(head, b"0123");
        assert_eq!(f.read_rest(head).unwrap(), b"0123456789");
        assert_eq!(mib(64 << 20), "64 MiB");
    }
}
