//! The `tandem` binary's end-to-end tests, one binary (one link instead
//! of three): the commands against the library, `eval`/`simulate`, and
//! `train`/`query`/`export`/`resume`.

mod commands;
mod eval;
mod fuzz;
mod refusals;
mod train;
