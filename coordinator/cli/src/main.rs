//! `tandem`: the command-line tool, a thin layer over the `tandem` library.

// Every failure a user can cause must be reported, not panic.
#![cfg_attr(not(test), deny(clippy::unwrap_used, clippy::expect_used))]

// First: its `outln!`/`out!` serve every module below.
#[macro_use]
mod output;
mod cli;
mod commands;
mod figures;
mod local;
mod plot;

use clap::Parser;
use std::process::ExitCode;

fn main() -> ExitCode {
    let cli = cli::Cli::parse();
    match commands::run(cli.command) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {}", output::error_report(&e));
            ExitCode::FAILURE
        }
    }
}
