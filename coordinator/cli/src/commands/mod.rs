//! One module per command; each takes its parsed arguments and returns an
//! error for `main` to report.

pub mod bench;
pub mod bench_decide;
pub mod config;
pub mod cost;
pub mod diagnose;
pub mod eval;
pub mod fly;
pub mod policy;
pub mod roll_library;
pub mod sample;
pub mod simulate;
pub mod status;
pub mod store;
pub mod train;

use crate::cli::{
    BenchCommand, Command, ConfigCommand, ConfigSource, PolicyCommand, SampleCommand, StoreCommand,
    DEFAULT_PRESET,
};
use anyhow::{Context, Result};
use tandem::Config;

/// Runs one parsed command.
pub fn run(cmd: Command) -> Result<()> {
    match cmd {
        Command::Config(ConfigCommand::Show { source }) => config::show(&source),
        Command::RollLibrary(args) => roll_library::run(&args),
        Command::Cost(args) => cost::run(&args),
        Command::Sample(SampleCommand::Uav(args)) => sample::uav(&args),
        Command::Sample(SampleCommand::Target(args)) => sample::target(&args),
        Command::Train(args) => train::run(&args),
        Command::Policy(PolicyCommand::List { store }) => policy::list(&store.store),
        Command::Policy(PolicyCommand::Show { job, store }) => policy::show(&job, &store.store),
        Command::Policy(PolicyCommand::Query(args)) => policy::query(&args),
        Command::Policy(PolicyCommand::Export(args)) => policy::export(&args),
        Command::Policy(PolicyCommand::Diff { a, b, store }) => policy::diff(&a, &b, &store.store),
        Command::Status(args) => status::run(&args),
        Command::Store(StoreCommand::Verify { jobs, store }) => store::verify(&jobs, &store.store),
        Command::Bench(BenchCommand::Workers(args)) => bench::workers(&args),
        Command::Bench(BenchCommand::Store(args)) => bench::store(&args),
        Command::Bench(BenchCommand::Decide(args)) => bench_decide::decide(&args),
        Command::Eval(args) => eval::run(&args),
        Command::Diagnose(args) => diagnose::run(&args),
        Command::Simulate(args) => simulate::run(&args),
        Command::Fly(args) => fly::run(&args),
    }
}

/// The name a job gets when `--job` is not given.
pub fn default_job_name(src: &ConfigSource) -> String {
    match (&src.config, &src.preset) {
        (Some(path), _) => path
            .file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_else(|| "job".into()),
        (None, Some(name)) => name.clone(),
        (None, None) => DEFAULT_PRESET.to_string(),
    }
}

/// A runtime for the store's async API (the CPU work runs on rayon).
pub fn runtime() -> Result<tokio::runtime::Runtime> {
    Ok(tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()?)
}

/// A runtime for serving RPCs (the CPU work still runs on rayon).
pub fn server_runtime() -> Result<tokio::runtime::Runtime> {
    Ok(tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()?)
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

/// The rayon pool of a `--threads` flag: `n` threads, or one per core.
pub fn thread_pool(threads: Option<u64>) -> Result<rayon::ThreadPool> {
    let mut b = rayon::ThreadPoolBuilder::new();
    if let Some(n) = threads {
        b = b.num_threads(n as usize);
    }
    b.build().context("cannot start the worker threads")
}

/// This process's CPU time so far (user + system), in seconds.
pub fn cpu_seconds() -> f64 {
    // SAFETY: getrusage only writes the struct it is given, which is a
    // plain C struct for which all-zero bytes are a valid value.
    let mut ru: libc::rusage = unsafe { std::mem::zeroed() };
    // SAFETY: RUSAGE_SELF with a valid pointer to a rusage struct.
    if unsafe { libc::getrusage(libc::RUSAGE_SELF, &mut ru) } != 0 {
        return f64::NAN;
    }
    let t = |tv: libc::timeval| tv.tv_sec as f64 + tv.tv_usec as f64 * 1e-6;
    t(ru.ru_utime) + t(ru.ru_stime)
}
