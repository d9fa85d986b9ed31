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
    /// A FIFO nothing writes to: reading it would wait forever.
    #[error("a FIFO with no writer: nothing to read (give a regular file, or start the writer first)")]
    NoWriter,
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
    reader: std::io::Take<std::io::Chain<std::io::Cursor<Vec<u8>>, File>>,
    limit: u64,
}

/// Opens `path` for a read of at most `limit` bytes; a regular file
/// longer than that is refused here, before anything is read. A FIFO is
/// opened without blocking (opening one blocks until a writer comes): one
/// with no writer is [`BoundedError::NoWriter`]; with one, the read
/// blocks as for any pipe (a shell's `<(...)` works).
pub fn open(path: &Path, limit: u64) -> Result<BoundedFile, BoundedError> {
    let (file, first) = open_file(path)?;
    let meta = file.metadata()?;
    if meta.is_file() && meta.len() > limit {
        return Err(BoundedError::TooLarge {
            size: Some(meta.len()),
            limit,
        });
    }
    Ok(BoundedFile {
        reader: std::io::Cursor::new(first)
            .chain(file)
            .take(limit.saturating_add(1)),
        limit,
    })
}

/// The open file and any bytes already read from it (a FIFO's first).
#[cfg(unix)]
fn open_file(path: &Path) -> Result<(File, Vec<u8>), BoundedError> {
    use std::os::unix::fs::{FileTypeExt, OpenOptionsExt};
    use std::os::unix::io::AsRawFd;
    if !std::fs::metadata(path)?.file_type().is_fifo() {
        return Ok((File::open(path)?, Vec::new()));
    }
    let mut file = std::fs::OpenOptions::new()
        .read(true)
        .custom_flags(libc::O_NONBLOCK)
        .open(path)?;
    let mut first = vec![0u8; 4096];
    let n = match file.read(&mut first) {
        // End of file at once: no writer has the FIFO open.
        Ok(0) => return Err(BoundedError::NoWriter),
        Ok(n) => n,
        // A writer, no data yet: read on, blocking.
        Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => 0,
        Err(e) => return Err(e.into()),
    };
    first.truncate(n);
    let fd = file.as_raw_fd();
    // SAFETY: `fd` is the open descriptor `file` owns for this whole
    // block; F_GETFL/F_SETFL only read and set its status flags.
    let flags = unsafe { libc::fcntl(fd, libc::F_GETFL) };
    if flags < 0 || unsafe { libc::fcntl(fd, libc::F_SETFL, flags & !libc::O_NONBLOCK) } < 0 {
        return Err(std::io::Error::last_os_error().into());
    }
    Ok((file, first))
}

#[cfg(not(unix))]
fn open_file(path: &Path) -> Result<(File, Vec<u8>), BoundedError> {
    Ok((File::open(path)?, Vec::new()))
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

    #[test]
    fn a_fifo_without_a_writer_is_refused_and_one_with_a_writer_is_read() {
        let dir = tempfile::tempdir().unwrap();
        let fifo = dir.path().join("fifo");
        let c = std::ffi::CString::new(fifo.to_str().unwrap()).unwrap();
        // SAFETY: `c` is a valid NUL-terminated path for the call.
        assert_eq!(unsafe { libc::mkfifo(c.as_ptr(), 0o600) }, 0);
        assert!(matches!(read(&fifo, 100), Err(BoundedError::NoWriter)));
        let path = fifo.clone();
        let writer = std::thread::spawn(move || {
            use std::io::Write;
            // A reader that gave up (no writer yet) makes this write fail
            // (EPIPE): open and write again until one stays.
            while std::fs::OpenOptions::new()
                .write(true)
                .open(&path)
                .and_then(|mut w| w.write_all(b"seed = 1\n"))
                .is_err()
            {}
        });
        // The writer may open after us: retry until it has.
        let got = loop {
            match read(&fifo, 100) {
                Err(BoundedError::NoWriter) => std::thread::sleep(std::time::Duration::from_millis(5)),
                other => break other.unwrap(),
            }
        };
        writer.join().unwrap();
        assert_eq!(got, b"seed = 1\n");
    }
}
