//! `tandem config show`.

use crate::cli::ConfigSource;
use crate::output;
use anyhow::Result;

pub fn show(src: &ConfigSource) -> Result<()> {
    let cfg = super::resolve_config(src)?;
    output::emit(None, &cfg.to_toml_for_editing())
}
