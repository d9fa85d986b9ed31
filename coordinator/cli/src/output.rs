//! Writing results: atomic file replacement, the stdout/file choice, and
//! the one check that an output path is not a special file.

use anyhow::{Context, Result};
use std::io::Write;
use std::path::{Path, PathBuf};

/// The directory a new file at `path` lives in (`.` for a bare name).
fn parent_dir(path: &Path) -> PathBuf {
    match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
        _ => PathBuf::from("."),
    }
}

/// Fails early, naming `flag`, when `path`'s directory does not exist, so
/// a long computation is not thrown away (or half reported) at the end.
pub fn check_parent_dir(path: &Path, flag: &str) -> Result<()> {
    let dir = parent_dir(path);
    if !dir.is_dir() {
        anyhow::bail!(
            "{flag} {}: directory {} does not exist",
            path.display(),
            dir.display()
        );
    }
    Ok(())
}

/// What `path` is when it exists and is not a regular file (the link
/// itself for a symlink, not its target), else `None`.
pub fn special_kind(path: &Path) -> Option<&'static str> {
    let meta = std::fs::symlink_metadata(path).ok()?;
    let t = meta.file_type();
    if t.is_file() {
        return None;
    }
    #[cfg(unix)]
    {
        use std::os::unix::fs::FileTypeExt;
        if t.is_fifo() {
            return Some("a FIFO");
        }
        if t.is_char_device() {
            return Some("a character device");
        }
        if t.is_block_device() {
            return Some("a block device");
        }
        if t.is_socket() {
            return Some("a socket");
        }
    }
    Some(if t.is_symlink() {
        "a symbolic link"
    } else if t.is_dir() {
        "a directory"
    } else {
        "not a regular file"
    })
}

/// Refuses an output path that exists and is not a regular file: outputs
/// are replaced atomically (a new file renamed into place), which would
/// silently turn a device node, FIFO or symlink into a plain file. `what`
/// names the path in the message (a flag and the path).
fn refuse_special(path: &Path, what: &str) -> Result<()> {
    match special_kind(path) {
        None => Ok(()),
        Some(kind) => anyhow::bail!(
            "{what} is {kind}, not a regular file: Tandem writes its outputs as new files renamed into place, which would replace it; give the path of a regular file or a new one"
        ),
    }
}

/// The check of every output file a user names, before any work is done:
/// its directory exists and the path is not a special file.
pub fn check_output(path: &Path, flag: &str) -> Result<()> {
    check_parent_dir(path, flag)?;
    refuse_special(path, &format!("{flag} {}", path.display()))
}

/// Creates a temporary file next to `path` (same directory, so the final
/// rename stays on one file system and is atomic), keeping `path`'s
/// extension: some writers pick the format from it.
pub fn temp_beside(path: &Path) -> Result<tempfile::NamedTempFile> {
    // Every writer comes through here: the last line of defence for a
    // path no command checked up front (files inside an eval directory).
    refuse_special(path, &path.display().to_string())?;
    let dir = parent_dir(path);
    let suffix = path
        .extension()
        .map(|e| format!(".{}", e.to_string_lossy()))
        .unwrap_or_default();
    let mut b = tempfile::Builder::new();
    b.prefix(".tandem-").suffix(&suffix);
    // tempfile defaults to 0600; a result file should get the usual
    // 0666 & !umask, like any file the user creates.
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        b.permissions(std::fs::Permissions::from_mode(0o666));
    }
    b.tempfile_in(&dir)
        .with_context(|| format!("cannot create a temporary file in {}", dir.display()))
}

/// Moves a finished temporary file onto `path`, replacing it atomically.
pub fn persist(tmp: tempfile::NamedTempFile, path: &Path) -> Result<()> {
    // Again just before the rename: the path may have changed meanwhile.
    refuse_special(path, &path.display().to_string())?;
    tmp.persist(path)
        .map_err(|e| e.error)
        .with_context(|| format!("cannot write {}", path.display()))?;
    Ok(())
}

/// Writes `bytes` to `path` so that readers see the old file or the whole
/// new one, never a partial write; on failure the temporary is removed.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let mut tmp = temp_beside(path)?;
    tmp.write_all(bytes)
        .and_then(|_| tmp.as_file().sync_all())
        .with_context(|| format!("cannot write {}", path.display()))?;
    persist(tmp, path)
}

/// Writes `text` to `out` atomically, or to stdout when `out` is `None`.
/// `println!` for results on stdout: a reader that went away (`tandem
/// ... | head -1`) ends the output quietly instead of panicking (Rust
/// ignores SIGPIPE, and `println!` panics on the EPIPE that follows).
macro_rules! outln {
    ($($arg:tt)*) => {
        $crate::output::stdout_text(&format!("{}\n", format_args!($($arg)*)))
    };
}

/// `print!` as [`outln!`] does `println!`.
macro_rules! out {
    ($($arg:tt)*) => {
        $crate::output::stdout_text(&format!($($arg)*))
    };
}

/// Writes `text` to stdout; a closed pipe is not an error of ours (the
/// rest of the output is dropped), any other failure is reported once.
pub fn stdout_text(text: &str) {
    let mut so = std::io::stdout().lock();
    match so.write_all(text.as_bytes()).and_then(|_| so.flush()) {
        Ok(()) => {}
        Err(e) if e.kind() == std::io::ErrorKind::BrokenPipe => {}
        Err(e) => eprintln!("warning: cannot write to stdout: {e}"),
    }
}

pub fn emit(out: Option<&Path>, text: &str) -> Result<()> {
    match out {
        Some(p) => write_atomic(p, text.as_bytes()),
        None => {
            let mut so = std::io::stdout().lock();
            match so.write_all(text.as_bytes()).and_then(|_| so.flush()) {
                // The reader went away (`| head`): not an error of ours.
                Err(e) if e.kind() == std::io::ErrorKind::BrokenPipe => Ok(()),
                r => r.context("cannot write to stdout"),
            }
        }
    }
}

/// An error and its causes on one line, skipping a cause whose text the
/// message already contains (the library's errors embed their sources).
pub fn error_report(err: &anyhow::Error) -> String {
    let mut msg = err.to_string();
    for cause in err.chain().skip(1) {
        let c = cause.to_string();
        if !msg.contains(&c) {
            msg.push_str(": ");
            msg.push_str(&c);
        }
    }
    msg
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn atomic_write_replaces_and_leaves_no_temporaries() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("a.csv");
        write_atomic(&p, b"one").unwrap();
        write_atomic(&p, b"two").unwrap();
        assert_eq!(std::fs::read(&p).unwrap(), b"two");
        let names: Vec<_> = std::fs::read_dir(dir.path()).unwrap().collect();
        assert_eq!(names.len(), 1);
        #[cfg(unix)]
        {
            use std::os::unix::fs::PermissionsExt;
            // Readable by others unless the umask forbids it; never 0600.
            let mode = std::fs::metadata(&p).unwrap().permissions().mode() & 0o777;
            assert_ne!(mode, 0o600, "{mode:o}");
        }
    }

    #[test]
    fn atomic_write_into_missing_directory_fails_cleanly() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("missing").join("a.csv");
        let e = write_atomic(&p, b"x").unwrap_err();
        assert!(error_report(&e).contains("missing"), "{e:#}");
        assert!(!p.exists());
    }

    #[test]
    fn parent_dir_check_names_the_flag() {
        let dir = tempfile::tempdir().unwrap();
        assert!(check_parent_dir(&dir.path().join("a.csv"), "--out").is_ok());
        assert!(check_parent_dir(Path::new("bare.csv"), "--out").is_ok());
        let e = check_parent_dir(&dir.path().join("no/a.csv"), "--plot").unwrap_err();
        assert!(e.to_string().starts_with("--plot "), "{e}");
    }

    /// Every kind of special file is refused as an output and left as it
    /// was (the atomic rename used to replace it with a plain file).
    #[cfg(unix)]
    #[test]
    fn special_files_are_refused_as_outputs_and_left_alone() {
        let dir = tempfile::tempdir().unwrap();
        let target = dir.path().join("target.csv");
        std::fs::write(&target, b"keep").unwrap();
        let link = dir.path().join("link.csv");
        std::os::unix::fs::symlink(&target, &link).unwrap();
        let fifo = dir.path().join("fifo.csv");
        assert!(std::process::Command::new("mkfifo")
            .arg(&fifo)
            .status()
            .unwrap()
            .success());
        let sock = dir.path().join("sock.csv");
        let _listener = std::os::unix::net::UnixListener::bind(&sock).unwrap();
        let sub = dir.path().join("sub");
        std::fs::create_dir(&sub).unwrap();
        let cases = [
            (link.clone(), "a symbolic link"),
            (fifo, "a FIFO"),
            (sock, "a socket"),
            (sub, "a directory"),
            (Path::new("/dev/null").to_path_buf(), "a character device"),
        ];
        for (path, kind) in &cases {
            let e = check_output(path, "--out").unwrap_err().to_string();
            assert!(e.starts_with("--out ") && e.contains(kind), "{e}");
            if path.starts_with("/dev") {
                continue; // never written to, even were the check gone
            }
            let kind_before = std::fs::symlink_metadata(path).unwrap().file_type();
            let e = error_report(&write_atomic(path, b"new").unwrap_err());
            assert!(e.contains(kind), "{e}");
            assert_eq!(std::fs::symlink_metadata(path).unwrap().file_type(), kind_before);
        }
        assert_eq!(std::fs::read(&target).unwrap(), b"keep");
        // A regular file or a new path is fine.
        check_output(&target, "--out").unwrap();
        check_output(&dir.path().join("new.csv"), "--out").unwrap();
        let leftovers = std::fs::read_dir(dir.path()).unwrap().count();
        assert_eq!(leftovers, 5, "no temporaries left");
    }

    #[test]
    fn report_skips_duplicated_causes() {
        let inner = std::io::Error::other("disk full");
        let e = anyhow::Error::new(inner).context("cannot write x: disk full");
        assert_eq!(error_report(&e), "cannot write x: disk full");
        let e = anyhow::Error::new(std::io::Error::other("denied")).context("cannot write y");
        assert_eq!(error_report(&e), "cannot write y: denied");
    }
}
