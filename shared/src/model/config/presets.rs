//! The presets embedded in the binary (`shared/presets/*.toml`) and
//! [`Config::preset`], which loads one.

use super::error::ConfigError;
use super::sections::Config;

const PAPER_TOML: &str = include_str!("../../../presets/paper.toml");
const QUICK_TOML: &str = include_str!("../../../presets/quick.toml");

/// Names of the embedded presets.
pub const PRESETS: [&str; 2] = ["paper", "quick"];

impl Config {
    /// An embedded preset, validated.
    pub fn preset(name: &str) -> Result<Self, ConfigError> {
        let text = match name {
            "paper" => PAPER_TOML,
            "quick" => QUICK_TOML,
            other => return Err(ConfigError::UnknownPreset(other.to_string())),
        };
        Self::from_toml_str(text, &format!("<preset {name}>"))
    }
}
