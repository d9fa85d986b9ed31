//! One module per command; each takes its parsed arguments and returns an
//! error for `main` to report.

pub mod config;
pub mod cost;
pub mod roll_library;
pub mod sample;

use crate::cli::{Command, ConfigCommand, ConfigSource, SampleCommand, DEFAULT_PRESET};
use anyhow::Result;
use tandem::Config;

/// Runs one parsed command.
pub fn run(cmd: Command) -> Result<()> {
    match cmd {
        Command::Config(ConfigCommand::Show { source }) => config::show(&source),
        Command::RollLibrary(args) => roll_library::run(&args),
        Command::Cost(args) => cost::run(&args),
        Command::Sample(SampleCommand::Uav(args)) => sample::uav(&args),
        Command::Sample(SampleCommand::Target(args)) => sample::target(&args),
    }
}

/// The validated configuration named on the command line.
pub fn resolve_config(src: &ConfigSource) -> Result<Config> {
    // clap rejects both flags together; `--config` wins only for safety.
    let cfg = match (&src.config, &src.preset) {
        (Some(path), _) => Config::from_file(path)?,
        (None, Some(name)) => Config::preset(name)?,
        (None, None) => Config::preset(DEFAULT_PRESET)?,
    };
    Ok(cfg)
}
