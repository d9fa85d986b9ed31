//! What a config refuses: the error type (always naming the field), the
//! helper that builds one, and the bound on a config file's size. The
//! bottom of the config's files: loading and validation both report these.

/// Largest config file read (1 MiB).
pub const MAX_CONFIG_BYTES: u64 = 1 << 20;

/// A configuration problem, always naming the field (dotted TOML path).
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("config field `{field}`: {rule}")]
    Invalid { field: String, rule: String },
    #[error("config file {path}: {source}")]
    Parse {
        path: String,
        #[source]
        source: Box<toml::de::Error>,
    },
    #[error("config file {path}: {source}")]
    Io {
        path: String,
        #[source]
        source: std::io::Error,
    },
    /// `known` lists [`PRESETS`](super::PRESETS), filled in where the name
    /// is looked up (so the message cannot drift from the list).
    #[error("unknown preset `{name}` (known: {known})")]
    UnknownPreset { name: String, known: String },
}

pub(super) fn invalid(field: &str, rule: impl Into<String>) -> ConfigError {
    ConfigError::Invalid {
        field: field.to_string(),
        rule: rule.into(),
    }
}
