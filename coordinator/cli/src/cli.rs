//! Command-line types (clap derive). Parsing and the small value parsers live
//! here; what each command does lives in `commands/`.

use clap::{Args, Parser, Subcommand};
use std::path::PathBuf;
use tandem::model::config::{MAX_HORIZON, MAX_RUNS, MAX_STEPS};
use tandem::strategy::rollout::MAX_ROLLOUT_FUTURES;

#[derive(Debug, Parser)]
#[command(
    name = "tandem",
    version,
    about = "Policies for two camera UAVs tracking a ground target",
    long_about = "Policies for two camera UAVs tracking a ground target.\n\n\
        Units at this edge: metres, seconds, degrees. World frame: x east, y north, \
        headings counter-clockwise from east, positive roll = right wing down (turns clockwise)."
)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Debug, Subcommand)]
pub enum Command {
    /// Inspect configurations.
    #[command(subcommand)]
    Config(ConfigCommand),
    /// Write the job's roll library as CSV and print its content hash.
    RollLibrary(RollLibraryArgs),
    /// Fused and individual geolocation error (m^2) for two UAV positions.
    Cost(CostArgs),
    /// Sample vehicle transitions from the models.
    #[command(subcommand)]
    Sample(SampleCommand),
    /// Train a coordinated policy (regression Monte Carlo backward pass).
    Train(TrainArgs),
    /// Inspect, query and export trained policies.
    #[command(subcommand)]
    Policy(PolicyCommand),
    /// Progress of a running training job.
    Status(StatusArgs),
    /// Check the policy store.
    #[command(subcommand)]
    Store(StoreCommand),
    /// Benchmarks of the distributed job.
    #[command(subcommand)]
    Bench(BenchCommand),
    /// Evaluate a trained policy against the baselines (SPEC 8): summary,
    /// report and figures in --out.
    Eval(EvalArgs),
    /// Screen a trained policy in seconds: on states of its own closed
    /// loop, how often its action is rollout's (threshold 0) on a base
    /// policy, and the regret where it is not.
    Diagnose(DiagnoseArgs),
    /// One closed-loop run of a strategy: every vehicle's state per step as CSV.
    Simulate(SimulateArgs),
    /// Fly an exported policy over MAVLink: telemetry of both aircraft and
    /// the target in, one roll setpoint per aircraft every Ts out.
    Fly(FlyArgs),
}

#[derive(Debug, Subcommand)]
pub enum BenchCommand {
    /// 1, 2, ... local workers (one thread each) vs the single-process pass.
    Workers(BenchWorkersArgs),
    /// Decision time as a distribution: the fitted policy, the decoupled
    /// policy and rollout on it (unlimited and budgeted), one decision at a
    /// time on one pinned CPU, idle and with another CPU saturated.
    Decide(BenchDecideArgs),
    /// Time to find a job's newest manifest (what every resume and `policy`
    /// command does first) with a long manifest history.
    Store(BenchStoreArgs),
}

#[derive(Debug, Args)]
pub struct BenchDecideArgs {
    /// The coordinated job whose fitted policy is timed (its config is the
    /// model rollout simulates).
    #[arg(long, value_name = "JOB")]
    pub job: String,
    /// The uncoordinated job: the decoupled policy, and rollout's base.
    #[arg(long, value_name = "JOB")]
    pub uncoordinated: String,
    #[command(flatten)]
    pub store: StoreArg,
    /// Decisions per strategy and condition (the states of one closed-loop
    /// run of the decoupled policy).
    #[arg(long, value_name = "N", default_value_t = 10_000, value_parser = count::<1, 10_000_000>)]
    pub decisions: u64,
    /// Rollout's budgets, as fractions of its unlimited median decision
    /// time in the same condition, comma-separated.
    #[arg(long = "budget-fractions", value_name = "F,F,...", value_delimiter = ',', default_values_t = [0.1, 0.25, 0.5])]
    pub fractions: Vec<f64>,
    /// The CPU to pin the deciding thread to [default: the last one this
    /// process may use]; the loaded condition spins another.
    #[arg(long, value_name = "CPU", value_parser = count_usize::<0, 1023>)]
    pub core: Option<usize>,
    /// Seed of the states' run and of rollout's futures.
    #[arg(long, allow_negative_numbers = true, value_parser = parse_seed, default_value_t = 0)]
    pub seed: u64,
    #[command(flatten)]
    pub rollout_params: RolloutArgs,
}

#[derive(Debug, Args)]
pub struct BenchStoreArgs {
    /// Manifests in the throwaway job's history.
    #[arg(long, default_value_t = 10_000, value_parser = clap::value_parser!(u64).range(1..=1_000_000))]
    pub manifests: u64,
    /// Timed lookups of each kind (the median is reported).
    #[arg(long, default_value_t = 5, value_parser = clap::value_parser!(u32).range(1..=1000))]
    pub repeats: u32,
    #[command(flatten)]
    pub store: StoreArg,
}

#[derive(Debug, Args)]
pub struct BenchWorkersArgs {
    // The problem benchmarked: `quick` when neither `--preset` nor
    // `--config` is given (not the default preset: bench figures compare
    // across versions; `commands::bench::BENCH_PRESET`).
    #[command(flatten)]
    pub source: ConfigSource,
    /// Where the jobs that the config takes inputs from live
    /// (`iteration.base`, `regression.decoupled_values`): a
    /// policy-iteration config benches its own tasks. The benched job
    /// itself runs in a memory store.
    #[command(flatten)]
    pub store: StoreArg,
    /// Horizons K to run, comma-separated (same kernel and cells; K = 4
    /// gives tasks of realistic length in a few minutes, the preset's own K
    /// the real job) [default: 4; 1 for a policy-iteration config, whose
    /// one stationary step is the whole job].
    #[arg(long, value_name = "K,K,...", value_delimiter = ',', value_parser = count::<1, { MAX_HORIZON }>)]
    pub horizon: Vec<u64>,
    /// Worker counts to run, comma-separated.
    #[arg(long, value_name = "N,N,...", value_delimiter = ',', default_values_t = [1u32, 2], value_parser = clap::value_parser!(u32).range(0..=256))]
    pub workers: Vec<u32>,
    /// Rounds: every mode runs once per round, rounds one after another,
    /// and each row reports the median (and range) over the rounds, its
    /// speedup the median of the rounds' own ratios. A virtual machine's
    /// speed drifts by 10% between minutes (measured here), so a one-round
    /// ratio under 1.1 is within noise; 3 or 5 rounds pair it.
    #[arg(long, value_name = "N", default_value_t = 1, value_parser = clap::value_parser!(u32).range(1..=99))]
    pub rounds: u32,
    /// Internal: run one mode (`single` or a worker count) at one horizon
    /// in this process and print its result line. Every mode runs in a
    /// fresh child process this way, so none inherits another's heap.
    #[arg(long, hide = true, value_name = "MODE")]
    pub only: Option<String>,
}

/// Default policy store: a directory beside the working directory.
pub const DEFAULT_STORE: &str = "./tandem-store";

#[derive(Debug, Args)]
pub struct StoreArg {
    /// Policy store: a directory, file:///abs/dir or memory://.
    #[arg(long, value_name = "DIR|URL", default_value = DEFAULT_STORE)]
    pub store: String,
}

/// Baselines `tandem train --baseline` can train.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Baseline {
    Uncoordinated,
}

#[derive(Debug, Args)]
pub struct TrainArgs {
    #[command(flatten)]
    pub source: ConfigSource,
    /// Job name in the store [default: the preset's name, or the config file's stem].
    #[arg(long, value_name = "NAME")]
    pub job: Option<String>,
    #[command(flatten)]
    pub store: StoreArg,
    /// Train a baseline instead of the coordinated policy: `uncoordinated`
    /// is SPEC 7's single-UAV grid value iteration (evaluate it with
    /// `tandem eval --uncoordinated JOB`).
    #[arg(long, value_name = "BASELINE", value_enum)]
    pub baseline: Option<Baseline>,
    /// Workers started on this machine (talking to the coordinator over
    /// loopback gRPC); 0 waits for remote `tandem-worker`s.
    #[arg(long, value_name = "N", default_value_t = 2, value_parser = clap::value_parser!(u32).range(0..=256))]
    pub workers: u32,
    /// Threads per local worker [default: the cores divided among the workers].
    #[arg(long, value_name = "N", value_parser = count::<1, MAX_THREADS>)]
    pub threads: Option<u64>,
    /// Address the coordinator listens on [default: 127.0.0.1:0 (any free
    /// port) with local workers, 0.0.0.0:7070 with --workers 0].
    #[arg(long, value_name = "HOST:PORT")]
    pub listen: Option<String>,
    /// Continue the job from its last committed step and checkpointed
    /// tasks (inputs must match).
    #[arg(long, conflicts_with = "resume_if_exists")]
    pub resume: bool,
    /// Resume the job if it exists, else start it (for restarts under an
    /// orchestrator).
    #[arg(long)]
    pub resume_if_exists: bool,
    /// Errors only on stderr: no progress bar, no step lines, no log below
    /// ERROR (the result still goes to stdout).
    #[arg(long, conflicts_with = "log_lines")]
    pub quiet: bool,
    /// No progress bar: one line per committed step and the INFO log
    /// instead (for log files and orchestrators).
    #[arg(long)]
    pub log_lines: bool,
    /// JSON log lines on stderr (for clusters).
    #[arg(long)]
    pub log_json: bool,
    /// PEM certificate for TLS on the coordinator (with --tls-key).
    #[arg(long, value_name = "FILE", requires = "tls_key")]
    pub tls_cert: Option<PathBuf>,
    /// PEM private key for TLS on the coordinator (with --tls-cert).
    #[arg(long, value_name = "FILE", requires = "tls_cert")]
    pub tls_key: Option<PathBuf>,
    /// Most tasks in one lease.
    #[arg(long, value_name = "N", default_value_t = 64, value_parser = clap::value_parser!(u32).range(1..=100_000))]
    pub lease_tasks: u32,
    /// Heartbeat interval workers are told to keep, in milliseconds.
    #[arg(long, value_name = "MS", default_value_t = 2000, value_parser = clap::value_parser!(u64).range(50..=60_000))]
    pub heartbeat_ms: u64,
    /// A worker silent this long is lost and its leases are re-leased.
    #[arg(long, value_name = "MS", default_value_t = 15_000, value_parser = clap::value_parser!(u64).range(100..=3_600_000))]
    pub worker_timeout_ms: u64,
    /// A lease lives this long past its worker's last heartbeat.
    #[arg(long, value_name = "MS", default_value_t = 30_000, value_parser = clap::value_parser!(u64).range(100..=3_600_000))]
    pub lease_ttl_ms: u64,
    /// No lease lives longer than this, heartbeats or not (a hung worker).
    #[arg(long, value_name = "SECONDS", default_value_t = 1800, value_parser = clap::value_parser!(u64).range(1..=86_400))]
    pub lease_max_s: u64,
    /// Most attempts of one task (worker lost, expiry, retryable error).
    #[arg(long, value_name = "N", default_value_t = 10, value_parser = clap::value_parser!(u32).range(1..=1000))]
    pub max_attempts: u32,
    /// Finished tasks are checkpointed at most this often.
    #[arg(long, value_name = "MS", default_value_t = 5000, value_parser = clap::value_parser!(u64).range(10..=3_600_000))]
    pub checkpoint_ms: u64,
}

#[derive(Debug, Args)]
pub struct StatusArgs {
    /// Coordinator URL, e.g. http://localhost:7070.
    #[arg(long, value_name = "URL")]
    pub coordinator: String,
    /// PEM CA certificate for an https:// coordinator.
    #[arg(long, value_name = "FILE")]
    pub ca_cert: Option<PathBuf>,
    /// Print the raw status as JSON.
    #[arg(long)]
    pub json: bool,
}

#[derive(Debug, Subcommand)]
pub enum StoreCommand {
    /// Read back every object the newest manifest of each job names and
    /// check its content hash; exits 1 naming each damaged object.
    Verify {
        /// Only these jobs (default: every job in the store).
        #[arg(long = "job", value_name = "JOB")]
        jobs: Vec<String>,
        #[command(flatten)]
        store: StoreArg,
    },
}

#[derive(Debug, Subcommand)]
pub enum PolicyCommand {
    /// Jobs in the store and their state.
    List {
        #[command(flatten)]
        store: StoreArg,
    },
    /// Digest, provenance and fit diagnostics of JOB[@VERSION].
    Show {
        /// JOB or JOB@VERSION (manifest version; default the newest).
        #[arg(value_name = "JOB[@VERSION]")]
        job: String,
        #[command(flatten)]
        store: StoreArg,
    },
    /// The roll setpoints mu_0 chooses for a state.
    Query(QueryArgs),
    /// Write a deployment bundle (one verified file: the controller and
    /// everything it needs on the aircraft) of a trained job or of rollout
    /// on one.
    Export(ExportArgs),
    /// Compare two policies: inputs that differ, and per step how far
    /// their coefficients are apart.
    Diff {
        #[arg(value_name = "A[@VERSION]")]
        a: String,
        #[arg(value_name = "B[@VERSION]")]
        b: String,
        #[command(flatten)]
        store: StoreArg,
    },
}

#[derive(Debug, Args)]
pub struct ExportArgs {
    /// The job to deploy: a coordinated job's fitted policy, an
    /// uncoordinated job's decoupled policy (or, with --strategy rollout,
    /// the base, as --base).
    #[arg(value_name = "JOB[@VERSION]", required_unless_present = "base")]
    pub job: Option<String>,
    /// What the bundle flies, named as in `tandem simulate`: coordinated
    /// (the fitted policy), uncoordinated (the decoupled policy) or rollout
    /// on the --base job's policy [default: the job's own policy].
    #[arg(long, value_name = "NAME", value_parser = ["coordinated", "uncoordinated", "rollout"])]
    pub strategy: Option<String>,
    /// Rollout's base job (coordinated or uncoordinated).
    #[arg(long, value_name = "JOB[@VERSION]", conflicts_with = "job")]
    pub base: Option<String>,
    #[command(flatten)]
    pub rollout_params: RolloutArgs,
    /// Seed of rollout's futures [default: the base job's seed].
    #[arg(long, allow_negative_numbers = true, value_parser = parse_seed)]
    pub seed: Option<u64>,
    /// Write the `.tdp` file of earlier releases instead (a coordinated
    /// job's Q_0 alone; `tandem fly` then needs its --config beside it).
    #[arg(long)]
    pub tdp: bool,
    #[command(flatten)]
    pub store: StoreArg,
    /// Output file (written atomically).
    #[arg(long, value_name = "FILE")]
    pub out: PathBuf,
}

#[derive(Debug, Args)]
pub struct QueryArgs {
    /// Trained job in the store (JOB or JOB@VERSION).
    #[arg(
        long,
        value_name = "JOB[@VERSION]",
        conflicts_with = "policy",
        required_unless_present = "policy"
    )]
    pub job: Option<String>,
    /// A deployment file from `tandem policy export` (a bundle of any
    /// kind, or a `.tdp`).
    #[arg(long, value_name = "FILE")]
    pub policy: Option<PathBuf>,
    /// Load a schema-2 policy file (written before files carried a
    /// checksum), which nothing can check for damage; refused without it.
    #[arg(long, requires = "policy")]
    pub accept_unchecked_policy: bool,
    #[command(flatten)]
    pub store: StoreArg,
    /// State x1,y1,psi1,r1,x2,y2,psi2,r2,v: positions (m) relative to the
    /// target in its frame (x forward, y left), headings relative to the
    /// target's (deg), roll states (deg, elements of the roll set), target
    /// speed (m/s).
    #[arg(long, value_name = "X1,Y1,PSI1,R1,X2,Y2,PSI2,R2,V", allow_hyphen_values = true, value_parser = parse_state9)]
    pub state: [f64; 9],
    /// Also print `Q_0(z, u)` of every allowed joint action (m^2, the
    /// expected barrier-augmented cost to go), lowest first.
    #[arg(long)]
    pub values: bool,
    /// Refuse a state outside the policy's domain instead of warning and
    /// clamping it into the nearest cell.
    #[arg(long)]
    pub strict: bool,
    /// The decision's sequence number (`seq` in `tandem fly`'s log): a
    /// rollout bundle's futures are drawn from the stream it keys.
    #[arg(long, value_name = "SEQ", default_value_t = 0)]
    pub decision: u64,
    /// Futures per action a rollout decision scored (`futures` in the log)
    /// [default: all N of the bundle].
    #[arg(long, value_name = "N", value_parser = count_usize::<0, { MAX_ROLLOUT_FUTURES }>)]
    pub futures: Option<usize>,
}

#[derive(Debug, Args)]
pub struct EvalArgs {
    /// Trained job to evaluate (JOB or JOB@VERSION); its config sets the
    /// protocol (evaluation, standoff sections).
    #[arg(long, value_name = "JOB[@VERSION]")]
    pub job: String,
    #[command(flatten)]
    pub store: StoreArg,
    /// Job of an uncoordinated (single-UAV grid DP) baseline to include;
    /// repeat for several (e.g. trained at K = 5, 10, 15): the summary
    /// names the best of them the decoupled reference.
    #[arg(long, value_name = "JOB")]
    pub uncoordinated: Vec<String>,
    /// Also fly the rollout strategy (SPEC 7.1) on top of BASE: `coordinated`
    /// (this job's policy) or one of the --uncoordinated jobs. Repeatable.
    #[arg(long, value_name = "BASE")]
    pub rollout: Vec<String>,
    #[command(flatten)]
    pub rollout_params: RolloutArgs,
    /// Steady-state runs [default: evaluation.runs of the job's config].
    #[arg(long, value_name = "N", value_parser = count::<1, { MAX_RUNS }>)]
    pub runs: Option<u64>,
    /// Seed of the evaluation streams [default: the job's seed].
    #[arg(long, allow_negative_numbers = true, value_parser = parse_seed, value_name = "S")]
    pub seed: Option<u64>,
    /// Transient runs [default: evaluation.transient_runs].
    #[arg(long, value_name = "N", value_parser = count::<1, { MAX_RUNS }>)]
    pub transient_runs: Option<u64>,
    /// Worker threads [default: all cores].
    #[arg(long, value_name = "N", value_parser = count::<1, MAX_THREADS>)]
    pub threads: Option<u64>,
    /// Also write every step (steps.csv) and every transient cost
    /// (transient.csv): runs x steps rows, large at the paper's N.
    #[arg(long)]
    pub raw: bool,
    /// Errors only on stderr: no progress bar (warnings about the
    /// results, such as states outside a domain, still print).
    #[arg(long)]
    pub quiet: bool,
    /// Output directory (created if absent).
    #[arg(long, value_name = "DIR")]
    pub out: PathBuf,
}

#[derive(Debug, Args)]
pub struct DiagnoseArgs {
    /// Trained job whose policy is screened (JOB or JOB@VERSION).
    #[arg(long, value_name = "JOB[@VERSION]")]
    pub job: String,
    #[command(flatten)]
    pub store: StoreArg,
    /// Rollout's base: an uncoordinated (decoupled) job, or `coordinated`
    /// for the screened job's own policy.
    #[arg(long, value_name = "JOB")]
    pub base: String,
    /// Closed-loop runs of the screened policy.
    #[arg(long, value_name = "N", default_value_t = 200, value_parser = count::<2, { MAX_RUNS }>)]
    pub runs: u64,
    /// States recorded per run.
    #[arg(long, value_name = "N", default_value_t = 10, value_parser = count::<1, { MAX_STEPS }>)]
    pub per_run: u64,
    /// Decisions between two recorded states of a run.
    #[arg(long, value_name = "N", default_value_t = 10, value_parser = count::<1, { MAX_STEPS }>)]
    pub every: u64,
    /// Decisions before the first recorded state [default: evaluation.warmup].
    #[arg(long, value_name = "N", value_parser = count::<0, { MAX_STEPS }>)]
    pub warmup: Option<u64>,
    /// Seed of the runs and the futures [default: the job's seed].
    #[arg(long, allow_negative_numbers = true, value_parser = parse_seed, value_name = "S")]
    pub seed: Option<u64>,
    /// Rollout: futures per action (N, at least 2).
    #[arg(long, value_name = "N", default_value_t = 32, value_parser = count::<2, { MAX_ROLLOUT_FUTURES }>)]
    pub futures: u64,
    /// Rollout: periods per future (H).
    #[arg(long, value_name = "H", default_value_t = 10, value_parser = count::<1, { MAX_HORIZON }>)]
    pub horizon: u64,
    /// Worker threads [default: all cores].
    #[arg(long, value_name = "N", value_parser = count::<1, MAX_THREADS>)]
    pub threads: Option<u64>,
    /// Also write the report and every state's verdicts as JSON.
    #[arg(long, value_name = "FILE")]
    pub json: Option<PathBuf>,
}

/// Rollout parameters (SPEC 7.1).
#[derive(Debug, Args, Clone)]
pub struct RolloutArgs {
    /// Rollout: futures per action (N, at least 2).
    #[arg(long, value_name = "N", default_value_t = 32, value_parser = count_usize::<2, { MAX_ROLLOUT_FUTURES }>)]
    pub rollout_futures: usize,
    /// Rollout: periods per future (H, at least 1).
    #[arg(long, value_name = "H", default_value_t = 10, value_parser = count_usize::<1, { MAX_HORIZON }>)]
    pub rollout_horizon: usize,
    /// Rollout: standard errors the gain over the base action must exceed.
    #[arg(long, value_name = "C", default_value_t = 2.0, allow_negative_numbers = true)]
    pub rollout_threshold: f64,
}

impl RolloutArgs {
    /// The parameters, validated (a bad flag names itself).
    pub fn params(&self, seed: u64) -> anyhow::Result<tandem::strategy::rollout::RolloutParams> {
        let p = tandem::strategy::rollout::RolloutParams {
            futures: self.rollout_futures,
            horizon: self.rollout_horizon,
            threshold: self.rollout_threshold,
            seed,
        };
        p.validate().map_err(|e| {
            let flag = match e {
                tandem::strategy::rollout::RolloutError::Futures(_) => "--rollout-futures",
                tandem::strategy::rollout::RolloutError::Horizon(_) => "--rollout-horizon",
                tandem::strategy::rollout::RolloutError::Threshold(_) => "--rollout-threshold",
            };
            anyhow::anyhow!("{flag}: {e}")
        })?;
        Ok(p)
    }
}

/// `--strategy`: the names of the library's one strategy registry, each
/// with its help line.
fn strategy_names() -> clap::builder::PossibleValuesParser {
    clap::builder::PossibleValuesParser::new(
        tandem::strategy::registry::REGISTRY
            .iter()
            .map(|e| clap::builder::PossibleValue::new(e.name).help(e.help)),
    )
}

#[derive(Debug, Args)]
pub struct SimulateArgs {
    /// Trained job (JOB or JOB@VERSION): its models, and its policy for
    /// --strategy coordinated.
    #[arg(long, value_name = "JOB[@VERSION]")]
    pub job: String,
    #[command(flatten)]
    pub store: StoreArg,
    /// Steps of Ts seconds.
    #[arg(long, value_name = "T", value_parser = count::<1, { MAX_STEPS }>)]
    pub steps: u64,
    /// Seed: the run is steady-state run 0 of `tandem eval --seed S`.
    #[arg(long, allow_negative_numbers = true, value_parser = parse_seed, value_name = "S")]
    pub seed: u64,
    /// Output CSV (written atomically).
    #[arg(long, value_name = "FILE")]
    pub out: PathBuf,
    /// Also draw the trajectory and time series (.png or .svg).
    #[arg(long, value_name = "FILE")]
    pub plot: Option<PathBuf>,
    #[arg(long, value_parser = strategy_names(), default_value = "coordinated")]
    pub strategy: String,
    /// Uncoordinated job (for --strategy uncoordinated, and as the rollout
    /// base with --rollout-base uncoordinated).
    #[arg(long, value_name = "JOB")]
    pub uncoordinated: Option<String>,
    /// Base policy of --strategy rollout.
    #[arg(long, value_enum, default_value = "coordinated")]
    pub rollout_base: RolloutBase,
    #[command(flatten)]
    pub rollout_params: RolloutArgs,
}

/// The base policy a rollout improves on.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum RolloutBase {
    /// The job's trained policy.
    Coordinated,
    /// The --uncoordinated job's per-UAV policies.
    Uncoordinated,
}

#[derive(Debug, Args)]
pub struct FlyArgs {
    /// The deployment file (`tandem policy export`): a bundle of any kind,
    /// or a `.tdp` with its --config.
    #[arg(long, value_name = "FILE")]
    pub policy: PathBuf,
    /// Load a schema-2 policy file (written before files carried a
    /// checksum), which nothing can check for damage; refused without it.
    #[arg(long)]
    pub accept_unchecked_policy: bool,
    /// The config the policy was trained with (its hash must match the
    /// policy's provenance): Ts, altitudes, airspeed and the standoff
    /// fallback come from it. A bundle carries its own: a flag given
    /// beside one must agree with it.
    #[command(flatten)]
    pub source: ConfigSource,
    /// A rollout bundle's decision budget (flight ms, scaled like Ts by
    /// --time-scale): futures are scored in rounds until another would
    /// overrun it; the base action is flown with fewer than two. Other
    /// kinds decide in microseconds and ignore it.
    #[arg(
        long,
        value_name = "MS",
        default_value_t = 100.0,
        allow_negative_numbers = true
    )]
    pub decision_budget_ms: f64,
    /// UDP address to receive MAVLink on (commands go back to the address
    /// each aircraft's telemetry comes from, or --uav1-addr/--uav2-addr).
    #[arg(long, value_name = "HOST:PORT", default_value = "0.0.0.0:14550")]
    pub listen: String,
    /// Where UAV 1's commands go [default: the source of its telemetry].
    #[arg(long, value_name = "HOST:PORT")]
    pub uav1_addr: Option<String>,
    /// Where UAV 2's commands go [default: the source of its telemetry].
    #[arg(long, value_name = "HOST:PORT")]
    pub uav2_addr: Option<String>,
    /// MAVLink system id of UAV 1.
    #[arg(long, value_name = "ID", default_value_t = 1, value_parser = clap::value_parser!(u8).range(1..))]
    pub uav1_sysid: u8,
    /// MAVLink system id of UAV 2.
    #[arg(long, value_name = "ID", default_value_t = 2, value_parser = clap::value_parser!(u8).range(1..))]
    pub uav2_sysid: u8,
    /// Component id the commands are addressed to (1: the autopilot).
    #[arg(long, value_name = "ID", default_value_t = 1)]
    pub uav_compid: u8,
    /// System id of the target track: FOLLOW_TARGET (or GLOBAL_POSITION_INT)
    /// from this system.
    #[arg(long, value_name = "ID", default_value_t = 3, value_parser = clap::value_parser!(u8).range(1..))]
    pub target_sysid: u8,
    /// This runtime's own system id (191: onboard computer).
    #[arg(long, value_name = "ID", default_value_t = 191, value_parser = clap::value_parser!(u8).range(1..))]
    pub own_sysid: u8,
    /// Origin of the local frame as LAT,LON (deg) [default: the first
    /// position received].
    #[arg(long, value_name = "LAT,LON", allow_hyphen_values = true, value_parser = parse_lat_lon)]
    pub origin: Option<[f64; 2]>,
    /// A fix older than this (s, by its arrival here) is stale.
    #[arg(long, value_name = "S", default_value_t = 1.0, allow_negative_numbers = true)]
    pub stale_s: f64,
    /// After the last policy decision, hold its command at most this long
    /// (s) while telemetry is stale, then fall back.
    #[arg(long, value_name = "S", default_value_t = 4.0, allow_negative_numbers = true)]
    pub hold_s: f64,
    /// Loiter bank of the fallback (deg, an element of the roll set;
    /// positive = right wing down, a clockwise circle) [default: the
    /// smallest positive roll of the set].
    #[arg(long, value_name = "DEG", allow_negative_numbers = true)]
    pub fallback_roll_deg: Option<f64>,
    /// A measured roll farther than this (deg) from every roll-set value is
    /// replaced by the last commanded setpoint (with a warning).
    #[arg(
        long,
        value_name = "DEG",
        default_value_t = 5.0,
        allow_negative_numbers = true
    )]
    pub roll_tolerance_deg: f64,
    /// Warn when an aircraft's height above the target differs from the
    /// config's altitude by more than this (m).
    #[arg(long, value_name = "M", default_value_t = 15.0, allow_negative_numbers = true)]
    pub alt_tolerance_m: f64,
    /// After each Ts tick, wait at most this long (s) for every source's
    /// next position fix before deciding (the freshest state).
    #[arg(long, value_name = "S", default_value_t = 0.3, allow_negative_numbers = true)]
    pub max_wait_s: f64,
    /// Pitch of the attitude setpoint (deg, positive nose up).
    #[arg(
        long,
        value_name = "DEG",
        default_value_t = 0.0,
        allow_negative_numbers = true
    )]
    pub pitch_deg: f64,
    /// Thrust of the attitude setpoint (0..1) [default: none, the
    /// autopilot keeps its own throttle (THROTTLE_IGNORE)].
    #[arg(long, value_name = "F", allow_negative_numbers = true)]
    pub thrust: Option<f64>,
    /// Re-send the current setpoints this often (Hz, wall clock; PX4
    /// offboard needs > 2 Hz, ArduPlane GUIDED drops a setpoint after 3 s).
    #[arg(long, value_name = "HZ", default_value_t = 5.0, allow_negative_numbers = true)]
    pub resend_hz: f64,
    /// Run this many times faster than real time (tests and simulators;
    /// every duration above is in flight seconds).
    #[arg(long, value_name = "F", default_value_t = 1.0, allow_negative_numbers = true)]
    pub time_scale: f64,
    /// Stop after this many flight seconds [default: until SIGINT/SIGTERM].
    #[arg(long, value_name = "S", allow_negative_numbers = true)]
    pub duration_s: Option<f64>,
    /// Refuse a state outside the policy's domain (fall back) instead of
    /// clamping it with a warning.
    #[arg(long)]
    pub strict: bool,
    /// Refuse (hold, then fall back) a state whose position lies more
    /// than this beyond the policy's domain (m), even without --strict.
    #[arg(
        long,
        value_name = "M",
        default_value_t = 150.0,
        allow_negative_numbers = true
    )]
    pub domain_margin_m: f64,
    /// A measured roll farther than this (deg) from the roll commanded a
    /// period earlier is a miss; --follow-periods misses among the last
    /// twice as many decisions raise an alarm (STATUSTEXT), level the
    /// aircraft for --level-s and hand it back to its autopilot.
    #[arg(
        long,
        value_name = "DEG",
        default_value_t = 15.0,
        allow_negative_numbers = true
    )]
    pub follow_margin_deg: f64,
    /// Misses that raise the roll-following alarm (see --follow-margin-deg).
    #[arg(long, value_name = "N", default_value_t = 3, value_parser = count_usize::<1, 100>)]
    pub follow_periods: usize,
    /// Wings level this long (flight s) after a roll-following alarm,
    /// then no setpoints: the autopilot's own mode takes over.
    #[arg(long, value_name = "S", default_value_t = 10.0, allow_negative_numbers = true)]
    pub level_s: f64,
    /// Decision log, one JSON object a line (replace an existing file).
    #[arg(long, value_name = "FILE", default_value = "fly-log.jsonl")]
    pub log: PathBuf,
}

/// Parses a seed: any integer from 0 to 2^64 - 1 (a negative one is
/// refused by name, not as an unexpected argument).
pub fn parse_seed(s: &str) -> Result<u64, String> {
    s.trim()
        .parse::<u64>()
        .map_err(|_| format!("a seed is an integer from 0 to {}, got `{s}`", u64::MAX))
}

/// Parses `LAT,LON` in degrees.
pub fn parse_lat_lon(s: &str) -> Result<[f64; 2], String> {
    let parts: Vec<&str> = s.split(',').map(str::trim).collect();
    if parts.len() != 2 {
        return Err(format!(
            "expected LAT,LON (two numbers, deg), got {} value(s)",
            parts.len()
        ));
    }
    let mut out = [0.0; 2];
    for (k, (p, (name, lim))) in parts.iter().zip([("LAT", 90.0), ("LON", 180.0)]).enumerate() {
        let x: f64 = p.parse().map_err(|_| format!("{name} = `{p}` is not a number"))?;
        if !x.is_finite() || x.abs() > lim {
            return Err(format!(
                "{name} = `{p}` must be a finite angle within [-{lim}, {lim}] deg"
            ));
        }
        out[k] = x;
    }
    Ok(out)
}

/// Parses nine comma-separated finite numbers.
pub fn parse_state9(s: &str) -> Result<[f64; 9], String> {
    let parts: Vec<&str> = s.split(',').map(str::trim).collect();
    if parts.len() != 9 {
        return Err(format!(
            "expected 9 comma-separated numbers x1,y1,psi1,r1,x2,y2,psi2,r2,v, got {}",
            parts.len()
        ));
    }
    let names = ["x1", "y1", "psi1", "r1", "x2", "y2", "psi2", "r2", "v"];
    let mut out = [0.0; 9];
    for (k, p) in parts.iter().enumerate() {
        let x: f64 = p
            .parse()
            .map_err(|_| format!("{} = `{p}` is not a number", names[k]))?;
        if !x.is_finite() {
            return Err(format!("{} = `{p}` is not finite", names[k]));
        }
        out[k] = x;
    }
    Ok(out)
}

/// Where the configuration comes from: an embedded preset or a TOML file.
#[derive(Debug, Clone, Args)]
pub struct ConfigSource {
    /// Embedded preset (paper, quick, standard, tiny) [default: standard].
    #[arg(long, value_name = "NAME", conflicts_with = "config")]
    pub preset: Option<String>,
    /// TOML configuration file (see `tandem config show` for the format).
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
}

/// The preset used when neither `--preset` nor `--config` is given.
pub use tandem::model::config::DEFAULT_PRESET;

#[derive(Debug, Subcommand)]
pub enum ConfigCommand {
    /// Print the resolved configuration as TOML.
    Show {
        #[command(flatten)]
        source: ConfigSource,
    },
}

#[derive(Debug, Args)]
pub struct RollLibraryArgs {
    /// Output CSV (r_deg,u_deg,traj,t_s,phi_deg); written atomically.
    #[arg(long, value_name = "FILE")]
    pub out: PathBuf,
    #[command(flatten)]
    pub source: ConfigSource,
}

#[derive(Debug, Args)]
pub struct CostArgs {
    /// UAV 1 as X,Y,H: planar position (m, target at the origin) and
    /// altitude above the target (m, > 0; overrides the config).
    #[arg(long, value_name = "X,Y,H", value_parser = parse_xyh, allow_hyphen_values = true)]
    pub uav1: [f64; 3],
    /// UAV 2 as X,Y,H (same meaning as --uav1).
    #[arg(long, value_name = "X,Y,H", value_parser = parse_xyh, allow_hyphen_values = true)]
    pub uav2: [f64; 3],
    #[command(flatten)]
    pub source: ConfigSource,
}

#[derive(Debug, Subcommand)]
pub enum SampleCommand {
    /// Sample UAV transitions from x = y = psi = 0 at roll --roll.
    ///
    /// Applies setpoint --setpoint for the first step, then holds it for the
    /// remaining steps. Prints (or writes) CSV `x,y,psi`, one row per sample:
    /// the final state, x east and y north in metres, heading psi in degrees
    /// counter-clockwise from east, in [-180, 180).
    Uav(SampleUavArgs),
    /// Sample target transitions from x = y = psi = 0 at speed --speed.
    ///
    /// Prints (or writes) CSV `x,y,psi,v`, one row per sample: the final
    /// state, x and y in metres, heading psi in degrees counter-clockwise
    /// from east in [-180, 180), speed v in m/s.
    Target(SampleTargetArgs),
}

/// Options shared by every sampler.
#[derive(Debug, Args)]
pub struct SampleCommon {
    /// Steps of Ts seconds to simulate.
    #[arg(long, value_name = "T", default_value_t = 1, value_parser = count::<1, { MAX_STEPS }>)]
    pub steps: u64,
    /// Number of independent samples.
    #[arg(long, value_name = "N", value_parser = count::<1, { MAX_RUNS }>)]
    pub n: u64,
    /// Seed of the sampling streams (sample i uses stream i).
    #[arg(long, allow_negative_numbers = true, value_parser = parse_seed, value_name = "S")]
    pub seed: u64,
    /// Write the CSV here (atomically) instead of to stdout.
    #[arg(long, value_name = "FILE")]
    pub out: Option<PathBuf>,
    /// Draw the samples to a .png or .svg file.
    #[arg(long, value_name = "FILE")]
    pub plot: Option<PathBuf>,
    #[command(flatten)]
    pub source: ConfigSource,
}

#[derive(Debug, Args)]
pub struct SampleUavArgs {
    /// Initial roll state r, degrees (an element of uav.roll_set_deg).
    #[arg(long, value_name = "DEG", allow_negative_numbers = true)]
    pub roll: f64,
    /// Roll setpoint u, degrees (must be in U(r) = {r - D, r, r + D}).
    #[arg(long, value_name = "DEG", allow_negative_numbers = true)]
    pub setpoint: f64,
    #[command(flatten)]
    pub common: SampleCommon,
}

#[derive(Debug, Args)]
pub struct SampleTargetArgs {
    /// Initial target speed, m/s (within [target.v_min, target.v_max]).
    #[arg(long, value_name = "V")]
    pub speed: f64,
    #[command(flatten)]
    pub common: SampleCommon,
}

/// Threads a command may ask for: far more cores than any machine here.
pub const MAX_THREADS: u64 = 4096;

/// Parses a count in `MIN..=MAX`. The upper bounds are the config's size
/// bounds (`tandem::model::config::SIZES`, docs/model.md) or their peers,
/// so a typo (`--steps 1000000000000`) is refused at once instead of
/// running for years or allocating until the process dies.
pub fn count<const MIN: u64, const MAX: u64>(s: &str) -> Result<u64, String> {
    match s.trim().parse::<u64>() {
        Ok(n) if n < MIN => Err(format!("must be at least {MIN}, got {n}")),
        Ok(n) if n > MAX => Err(format!(
            "{n} is over the bound {MAX} (docs/model.md, \"Size bounds\")"
        )),
        Ok(n) => Ok(n),
        Err(_) => Err(format!("`{s}` is not a whole number")),
    }
}

/// [`count`] for a `usize` argument.
pub fn count_usize<const MIN: u64, const MAX: u64>(s: &str) -> Result<usize, String> {
    count::<MIN, MAX>(s).map(|n| n as usize)
}

/// Parses `X,Y,H`: three finite numbers, `H > 0`. clap prefixes the flag name.
pub fn parse_xyh(s: &str) -> Result<[f64; 3], String> {
    let parts: Vec<&str> = s.split(',').map(str::trim).collect();
    if parts.len() != 3 {
        return Err(format!(
            "expected X,Y,H (three comma-separated numbers), got {} value(s)",
            parts.len()
        ));
    }
    let mut out = [0.0; 3];
    for (k, (p, name)) in parts.iter().zip(["X", "Y", "H"]).enumerate() {
        let x: f64 = p.parse().map_err(|_| format!("{name} = `{p}` is not a number"))?;
        if !x.is_finite() {
            return Err(format!("{name} = `{p}` is not finite"));
        }
        out[k] = x;
    }
    if out[2] <= 0.0 {
        return Err(format!(
            "altitude H = {} must be positive (m above the target)",
            out[2]
        ));
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::CommandFactory;

    #[test]
    fn cli_definition_is_consistent() {
        Cli::command().debug_assert();
    }

    #[test]
    fn counts_must_be_positive_integers() {
        let parse = count::<1, 10>;
        assert_eq!(parse("3"), Ok(3));
        assert!(parse("0").unwrap_err().contains("at least 1"));
        assert!(parse("-1").is_err());
        assert!(parse("2.5").is_err());
        assert_eq!(parse("10"), Ok(10));
        assert!(parse("11").unwrap_err().contains("over the bound 10"));
    }

    /// Every integer argument of every command but stream keys refuses a huge
    /// count (`simulate --steps 1000000000000` and `eval --runs` of as
    /// many used to run on without a word): found by walking the command
    /// tree, so a new count flag without a bound fails here.
    #[test]
    fn every_count_argument_has_an_upper_bound() {
        use std::any::TypeId;
        fn walk(cmd: &clap::Command, path: &str, checked: &mut Vec<String>) {
            for arg in cmd.get_arguments() {
                let parser = arg.get_value_parser();
                let ty = parser.type_id();
                let integer = [TypeId::of::<u64>(), TypeId::of::<u32>(), TypeId::of::<usize>()]
                    .iter()
                    .any(|t| ty == *t);
                // Seeds and a decision's sequence number key streams: any
                // u64 is a valid key, none is a count.
                if !integer || ["seed", "decision"].contains(&arg.get_id().as_str()) {
                    continue;
                }
                let name = format!("{path} --{}", arg.get_id());
                let long = arg.get_long().expect("count arguments are flags");
                // The argument alone, so the parse tests its value parser only.
                let alone = clap::Command::new("t").arg(arg.clone().required(false));
                for huge in ["1000000000000", "18446744073709551615"] {
                    let r = alone
                        .clone()
                        .try_get_matches_from(["t", &format!("--{long}"), huge]);
                    assert!(r.is_err(), "{name} accepts {huge}");
                }
                checked.push(name);
            }
            for sub in cmd.get_subcommands() {
                walk(sub, &format!("{path} {}", sub.get_name()), checked);
            }
        }
        let mut checked = Vec::new();
        walk(&Cli::command(), "tandem", &mut checked);
        for want in [
            "tandem simulate --steps",
            "tandem eval --runs",
            "tandem eval --transient_runs",
        ] {
            assert!(
                checked.iter().any(|c| c == want),
                "{want} not found in {checked:?}"
            );
        }
        // As a user meets it: the flag, the value and the bound.
        for (args, flag, bound) in [
            (
                &[
                    "simulate",
                    "--job",
                    "j",
                    "--seed",
                    "1",
                    "--out",
                    "o.csv",
                    "--steps",
                    "1000000000000",
                ][..],
                "--steps",
                MAX_STEPS,
            ),
            (
                &["eval", "--job", "j", "--out", "o", "--runs", "1000000000000"][..],
                "--runs",
                MAX_RUNS,
            ),
        ] {
            let e = Cli::try_parse_from(std::iter::once("tandem").chain(args.iter().copied()))
                .unwrap_err()
                .to_string();
            assert!(
                e.contains(flag) && e.contains("1000000000000") && e.contains(&bound.to_string()),
                "{e}"
            );
        }
    }

    #[test]
    fn state9_parses_and_names_bad_fields() {
        assert_eq!(parse_state9("1,2,3,0,5,6,7,-15,8.5").unwrap()[7], -15.0);
        assert!(parse_state9("1,2,3").unwrap_err().contains("9"));
        assert!(parse_state9("1,2,3,0,5,6,x,0,8").unwrap_err().contains("psi2"));
        assert!(parse_state9("1,2,3,0,5,6,7,0,inf").unwrap_err().contains("v ="));
    }

    #[test]
    fn xyh_accepts_three_numbers() {
        assert_eq!(parse_xyh("1,-2.5, 40").unwrap(), [1.0, -2.5, 40.0]);
    }

    #[test]
    fn xyh_rejects_bad_input() {
        assert!(parse_xyh("1,2").unwrap_err().contains("three"));
        assert!(parse_xyh("1,2,3,4").unwrap_err().contains("three"));
        assert!(parse_xyh("1,a,3").unwrap_err().contains("Y"));
        assert!(parse_xyh("1,2,inf").unwrap_err().contains("finite"));
        assert!(parse_xyh("1,2,NaN").unwrap_err().contains("finite"));
        assert!(parse_xyh("1,2,0").unwrap_err().contains("positive"));
        assert!(parse_xyh("1,2,-5").unwrap_err().contains("positive"));
    }
}
