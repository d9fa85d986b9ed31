//! The presets embedded in the binary (`shared/presets/*.toml`) and
//! [`Config::preset`], which loads one.

use super::error::ConfigError;
use super::sections::Config;

const PAPER_TOML: &str = include_str!("../../../presets/paper.toml");
const QUICK_TOML: &str = include_str!("../../../presets/quick.toml");
const STANDARD_TOML: &str = include_str!("../../../presets/standard.toml");
const TINY_TOML: &str = include_str!("../../../presets/tiny.toml");

/// Names of the embedded presets. `standard` is the default (quick's
/// problem at a finer relative-heading resolution: the best fitted policy
/// that trains in minutes, docs/results.md); `tiny` is the tests' one
/// small problem (seconds to train), and a smoke test for users.
pub const PRESETS: [&str; 4] = ["paper", "quick", "standard", "tiny"];

/// The preset a command uses when it is given neither a preset nor a
/// config file (the CLI and the Python package alike).
pub const DEFAULT_PRESET: &str = "standard";

impl Config {
    /// An embedded preset, validated.
    pub fn preset(name: &str) -> Result<Self, ConfigError> {
        let text = match name {
            "paper" => PAPER_TOML,
            "quick" => QUICK_TOML,
            "standard" => STANDARD_TOML,
            "tiny" => TINY_TOML,
            other => {
                return Err(ConfigError::UnknownPreset {
                    name: other.to_string(),
                    known: PRESETS.join(", "),
                })
            }
        };
        Self::from_toml_str(text, &format!("<preset {name}>"))
    }
}
