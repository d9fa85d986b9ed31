//! Command-line types (clap derive). Parsing and the small value parsers live
//! here; what each command does lives in `commands/`.

use clap::{Args, Parser, Subcommand};
use std::path::PathBuf;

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
}

/// Where the configuration comes from: an embedded preset or a TOML file.
#[derive(Debug, Clone, Args)]
pub struct ConfigSource {
    /// Embedded preset (paper, quick) [default: quick].
    #[arg(long, value_name = "NAME", conflicts_with = "config")]
    pub preset: Option<String>,
    /// TOML configuration file (see `tandem config show` for the format).
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
}

/// The preset used when neither `--preset` nor `--config` is given.
pub const DEFAULT_PRESET: &str = "quick";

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
    #[arg(long, value_name = "T", default_value_t = 1, value_parser = parse_at_least_one)]
    pub steps: u64,
    /// Number of independent samples.
    #[arg(long, value_name = "N", value_parser = parse_at_least_one)]
    pub n: u64,
    /// Seed of the sampling streams (sample i uses stream i).
    #[arg(long, value_name = "S")]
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

/// Parses a count that must be at least 1.
pub fn parse_at_least_one(s: &str) -> Result<u64, String> {
    match s.trim().parse::<u64>() {
        Ok(0) => Err("must be at least 1".into()),
        Ok(n) => Ok(n),
        Err(_) => Err(format!("`{s}` is not a whole number")),
    }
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
        assert_eq!(parse_at_least_one("3"), Ok(3));
        assert!(parse_at_least_one("0").unwrap_err().contains("at least 1"));
        assert!(parse_at_least_one("-1").is_err());
        assert!(parse_at_least_one("2.5").is_err());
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
