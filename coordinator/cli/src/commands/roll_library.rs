//! `tandem roll-library`: the job's roll library as CSV plus its hash.

use crate::cli::RollLibraryArgs;
use crate::output;
use anyhow::Result;
use tandem::RollLibrary;

pub fn run(args: &RollLibraryArgs) -> Result<()> {
    output::check_output(&args.out, "--out")?;
    let cfg = super::resolve_config(&args.source)?;
    let lib = RollLibrary::for_config(&cfg)?;
    output::write_atomic(&args.out, lib.to_csv().as_bytes())?;
    // The hash is of the content, so it matches what a re-import computes.
    output::emit(None, &format!("sha256 {}\n", lib.content_hash()))
}
