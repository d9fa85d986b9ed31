//! Reading a config: TOML text and stored bytes (parsed, then validated),
//! files (bounded, a relative roll library resolved against the file's
//! directory), and the stored form that names a library by content.

use super::domain::DERIVED_FIELDS;
use super::error::{invalid, ConfigError, MAX_CONFIG_BYTES};
use super::sections::{Config, LIBRARY_CONTENT_PREFIX};
use serde::Deserialize;
use std::path::Path;

/// Puts a placeholder where `table` leaves out a field of
/// [`DERIVED_FIELDS`] (so the sections deserialise as they are) and returns
/// those fields' indices, for [`Config::derive_absent`] to replace. A
/// section that is absent as a whole counts for `uncoordinated` (it has a
/// default) and is left to serde's error for `mesh` (it has none).
fn fill_placeholders(table: &mut toml::Table) -> Vec<usize> {
    let mut absent = Vec::new();
    for (i, (section, key)) in DERIVED_FIELDS.iter().enumerate() {
        let sec = match table.get_mut(*section) {
            Some(toml::Value::Table(t)) => t,
            None if *section == "uncoordinated" => {
                // Derived over the section's default grid.
                absent.push(i);
                continue;
            }
            _ => continue,
        };
        if !sec.contains_key(*key) {
            sec.insert((*key).to_string(), toml::Value::Float(1.0));
            absent.push(i);
        }
    }
    absent
}

impl Config {
    /// A config as stored bytes (a file, a job's config blob): strict
    /// UTF-8, then [`from_toml_str`](Self::from_toml_str); errors name
    /// `origin`. The one way every reader of a stored config decodes it.
    pub fn from_toml_bytes(bytes: Vec<u8>, origin: &str) -> Result<Self, ConfigError> {
        let text = String::from_utf8(bytes).map_err(|e| ConfigError::Io {
            path: origin.to_string(),
            source: std::io::Error::new(std::io::ErrorKind::InvalidData, format!("not UTF-8 text: {e}")),
        })?;
        Self::from_toml_str(&text, origin)
    }

    /// Parses and validates TOML text; `origin` names the source in errors.
    /// Fields of [`DERIVED_FIELDS`] that the text leaves out are derived
    /// from the aircraft ([`Config::derived_domain`]).
    pub fn from_toml_str(text: &str, origin: &str) -> Result<Self, ConfigError> {
        let parse = |e| ConfigError::Parse {
            path: origin.to_string(),
            source: Box::new(e),
        };
        let mut table: toml::Table = toml::from_str(text).map_err(parse)?;
        let absent = fill_placeholders(&mut table);
        let mut cfg: Config = if absent.is_empty() {
            // Parsed from the text itself, so errors point at its lines.
            toml::from_str(text).map_err(parse)?
        } else {
            Config::deserialize(toml::Value::Table(table)).map_err(parse)?
        };
        cfg.derive_absent(&absent);
        cfg.validate()?;
        Ok(cfg)
    }

    /// Reads, parses and validates a TOML file. A relative
    /// `roll_library.file` is resolved against the file's directory (not
    /// the working directory) and stored as an absolute path.
    pub fn from_file(path: &Path) -> Result<Self, ConfigError> {
        let io = |e| ConfigError::Io {
            path: path.display().to_string(),
            source: e,
        };
        // Bounded, so a wrong path (`/dev/zero`, a disk image) fails at once.
        let bytes = crate::num::bounded::read(path, MAX_CONFIG_BYTES).map_err(|e| match e {
            crate::num::bounded::BoundedError::Io(e) => io(e),
            too_big => io(std::io::Error::other(format!(
                "larger than {MAX_CONFIG_BYTES} bytes: not a Tandem config (they are a few KB): {too_big}"
            ))),
        })?;
        let mut cfg = Self::from_toml_bytes(bytes, &path.display().to_string())?;
        if let Some(file) = &cfg.roll_library.file {
            if Path::new(file).is_relative() && !file.starts_with(LIBRARY_CONTENT_PREFIX) {
                let dir = path.parent().unwrap_or(Path::new(""));
                let resolved = std::path::absolute(dir.join(file)).map_err(io)?;
                let resolved = resolved.to_str().ok_or_else(|| {
                    invalid(
                        "roll_library.file",
                        format!("`{file}` resolved against the config's directory is not UTF-8"),
                    )
                })?;
                cfg.roll_library.file = Some(resolved.to_string());
            }
        }
        Ok(cfg)
    }

    /// The config as a job stores, hashes and digests it: an imported roll
    /// library is named by its content hash (`sha256:<hex>`) instead of the
    /// path it was read from, so one library behind two paths is one job.
    /// A config without `roll_library.file` is returned unchanged.
    pub fn with_library_content(&self, content_hash: &str) -> Config {
        let mut c = self.clone();
        if c.roll_library.file.is_some() {
            c.roll_library.file = Some(format!("{LIBRARY_CONTENT_PREFIX}{content_hash}"));
        }
        c
    }
}
