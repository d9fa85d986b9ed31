//! Job configuration: every number of SPEC.md as a field, the embedded
//! presets, and validation that names the field and the rule it breaks.
//!
//! Units at this edge are the ones a user writes (degrees, metres, seconds);
//! the `*_rad` helpers convert for the models, which work in radians.

use serde::{Deserialize, Serialize};
use std::path::Path;

/// A configuration problem, always naming the field (dotted TOML path).
/// Largest config file read (1 MiB).
pub const MAX_CONFIG_BYTES: u64 = 1 << 20;

#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("config field `{field}`: {rule}")]
    Invalid { field: String, rule: String },
    #[error("config file {path}: {source}")]
    Parse {
        path: String,
        #[source]
        source: Box<toml::de::Error>,
    },
    #[error("config file {path}: {source}")]
    Io {
        path: String,
        #[source]
        source: std::io::Error,
    },
    #[error("unknown preset `{0}` (known: paper, quick)")]
    UnknownPreset(String),
}

fn invalid(field: &str, rule: impl Into<String>) -> ConfigError {
    ConfigError::Invalid {
        field: field.to_string(),
        rule: rule.into(),
    }
}

/// The complete, resolved configuration of a job.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Config {
    /// Job seed: every random stream is derived from it (SPEC 9).
    pub seed: u64,
    pub timing: Timing,
    pub uav: UavConfig,
    pub roll_library: RollLibraryConfig,
    pub target: TargetConfig,
    pub sensor: SensorConfig,
    pub mesh: MeshConfig,
    pub partition: PartitionConfig,
    pub regression: RegressionConfig,
    pub evaluation: EvaluationConfig,
    /// The uncoordinated baseline (SPEC 7). Defaults to the paper's grid so
    /// configs written before the section existed still load.
    #[serde(default)]
    pub uncoordinated: UncoordinatedConfig,
    /// Coordinated standoff tracking baseline (SPEC 7). Defaults to the
    /// paper's values so configs written before the section existed load.
    #[serde(default)]
    pub standoff: StandoffConfig,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Timing {
    /// Control period `Ts` in seconds (zero-order hold).
    pub ts: f64,
    /// Horizon `K` in steps.
    pub horizon: usize,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct UavConfig {
    /// Gravitational acceleration, m/s^2.
    pub gravity: f64,
    /// Mean airspeed `mu_s`, m/s.
    pub airspeed_mean: f64,
    /// Airspeed standard deviation `sigma_s`, m/s (symmetric triangle).
    pub airspeed_std: f64,
    /// Roll set `C` in degrees, strictly increasing, symmetric about 0.
    pub roll_set_deg: Vec<f64>,
    /// Setpoint increment `Delta` in degrees; every element of C is a multiple.
    pub roll_step_deg: f64,
    /// Altitudes above the target `(h1, h2)`, m.
    pub altitudes: [f64; 2],
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RollLibraryConfig {
    /// CSV file (`r_deg,u_deg,traj,t_s,phi_deg`) to import, relative to the
    /// config file's directory; when absent the default library is
    /// synthesised from the reduced roll-loop model below. A job's stored
    /// config has `sha256:<content hash>` here instead of the path.
    /// (No `skip_serializing_if`: binary formats need every field; TOML
    /// simply omits a `None`.)
    #[serde(default)]
    pub file: Option<String>,
    /// Trajectories per (r, u) pair, `N_phi`.
    pub trajectories: usize,
    /// Natural frequency range `wn ~ U[lo, hi]`, rad/s.
    pub wn: [f64; 2],
    /// Damping range `zeta ~ U[lo, hi]`.
    pub zeta: [f64; 2],
    /// Ornstein-Uhlenbeck gust time constant, s.
    pub gust_tau: f64,
    /// Gust stationary standard deviation, deg/s^2.
    pub gust_std_deg: f64,
    /// Fine integration step of the synthesis, s.
    pub integration_dt: f64,
    /// Stored grid step (at most 0.05 s), s.
    pub grid_dt: f64,
    /// Trajectories with |phi(Ts) - u| above this are redrawn, deg.
    pub settle_tol_deg: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TargetConfig {
    /// Acceleration bound `alpha`, m/s^2.
    pub accel_max: f64,
    /// Speed bounds `[v_min, v_max]`, m/s.
    pub v_min: f64,
    pub v_max: f64,
    /// Minimum turning radius `rho`, m.
    pub turn_radius_min: f64,
    /// Turn-rate bound `w_a`, rad/s.
    pub turn_rate_max: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SensorConfig {
    /// Variance of each camera Euler angle `sigma_theta^2`, deg^2.
    pub attitude_var_deg2: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MeshConfig {
    /// Mean planar distance `mu_rho`, m.
    pub rho_mean: f64,
    /// Planar distance standard deviation `sigma_rho`, m.
    pub rho_std: f64,
    /// Radii are kept in `(0, mu_rho + truncation * sigma_rho]`.
    pub truncation: f64,
    /// Barrier starts at `mu_rho + barrier_sigmas * sigma_rho` (SPEC 4).
    pub barrier_sigmas: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PartitionConfig {
    /// Cells along each coordinate of `chi = (x1, y1, psir1, x2, y2, psir2, v)`.
    pub cells: [usize; 7],
    /// Mesh points per kept cell, `m`.
    pub points_per_cell: usize,
}

/// Which symmetries reduce the problem (SPEC 6).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Symmetry {
    Paper,
    Exact,
    None,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RegressionConfig {
    /// Square-root lasso penalty; 0 means plain least squares.
    pub lambda: f64,
    pub symmetry: Symmetry,
    /// SPEC 6.1: common random numbers across the actions of one mesh
    /// point (the task stream is keyed without the action), so the fitted
    /// Q of two actions share their simulation noise and the argmin sees
    /// the contrast with less variance. Off in the paper; left out of the
    /// TOML when off, so existing configs and digests are unchanged.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub common_random_numbers: bool,
    /// SPEC 6.1 decoupled-value features: the uncoordinated job whose
    /// single-UAV action values `Q_unc_j,k(z_j, u_j)` join the basis
    /// (unpenalised). Written as a job name in the same store; a job
    /// stores it as `sha256:<hex>`, the content hash of the feature tables
    /// built from that job (so the digest names content, not a name). Left
    /// out of the TOML when absent.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub decoupled_values: Option<String>,
}

impl RegressionConfig {
    /// The content hash of the feature tables, once the job has resolved
    /// `decoupled_values` (`sha256:<hex>`); `None` for a job name or none.
    pub fn decoupled_blob(&self) -> Option<&str> {
        self.decoupled_values
            .as_deref()?
            .strip_prefix(LIBRARY_CONTENT_PREFIX)
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EvaluationConfig {
    /// Steady-state runs `N`.
    pub runs: usize,
    /// Steps per steady-state run (12 minutes at Ts = 2 s).
    pub steps: usize,
    /// Steps dropped before averaging (2 minutes).
    pub warmup: usize,
    /// Per-step cost threshold whose exceedance frequency is reported, m^2.
    pub cost_threshold: f64,
    /// Transient initial state `(x1, y1, psir1_deg, r1_deg, x2, y2, psir2_deg, r2_deg, v)`.
    pub transient_z0: [f64; 9],
    /// Transient runs.
    pub transient_runs: usize,
    /// Samples per action of the greedy baseline's one-step lookahead.
    #[serde(default = "default_greedy_samples")]
    pub greedy_samples: usize,
}

/// A field's plausible range: generous bounds that cover real small
/// fixed-wing UAVs and ground vehicles, so a typo (`1e300` m of altitude)
/// fails at load, naming the field, instead of training nonsense.
#[derive(Debug, Clone, Copy)]
pub struct Plausible {
    /// TOML path; for an array, every element (`uav.altitudes[i]`).
    pub field: &'static str,
    pub lo: f64,
    pub lo_open: bool,
    pub hi: f64,
    pub hi_open: bool,
    pub unit: &'static str,
}

impl std::fmt::Display for Plausible {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let (l, r) = (
            if self.lo_open { '(' } else { '[' },
            if self.hi_open { ')' } else { ']' },
        );
        write!(f, "{l}{}, {}{r}", show(self.lo), show(self.hi))?;
        if !self.unit.is_empty() {
            write!(f, " {}", self.unit)?;
        }
        Ok(())
    }
}

/// A number as a user would write it: `1e300`, not 301 digits.
fn show(x: f64) -> String {
    if x != 0.0 && !(1e-4..1e6).contains(&x.abs()) {
        format!("{x:e}")
    } else {
        format!("{x}")
    }
}

const fn open_closed(field: &'static str, lo: f64, hi: f64, unit: &'static str) -> Plausible {
    Plausible {
        field,
        lo,
        lo_open: true,
        hi,
        hi_open: false,
        unit,
    }
}

const fn closed(field: &'static str, lo: f64, hi: f64, unit: &'static str) -> Plausible {
    Plausible {
        field,
        lo,
        lo_open: false,
        hi,
        hi_open: false,
        unit,
    }
}

const fn open(field: &'static str, lo: f64, hi: f64, unit: &'static str) -> Plausible {
    Plausible {
        field,
        lo,
        lo_open: true,
        hi,
        hi_open: true,
        unit,
    }
}

/// The plausible range of every floating-point field (integer fields are
/// sizes, bounded by the work they ask for). Checked first by
/// [`Config::validate`]; the finer rules (support of the airspeed triangle,
/// grids dividing `Ts`, `v_min < v_max`, ...) follow.
pub const PLAUSIBLE: &[Plausible] = &[
    // A control period up to a minute.
    open_closed("timing.ts", 0.0, 60.0, "s"),
    // Earth is 9.81; anything from the Moon to 3 g.
    closed("uav.gravity", 1.0, 30.0, "m/s^2"),
    // Small fixed-wing UAVs cruise at 10-40 m/s; near zero, g/s blows up.
    closed("uav.airspeed_mean", 1.0, 100.0, "m/s"),
    closed("uav.airspeed_std", 0.0, 20.0, "m/s"),
    open("uav.roll_set_deg", -90.0, 90.0, "deg"),
    open("uav.roll_step_deg", 0.0, 90.0, "deg"),
    open_closed("uav.altitudes", 0.0, 5000.0, "m"),
    // Roll-loop bandwidth and damping of a small airframe: 2-20 rad/s, 0.3-2.
    open_closed("roll_library.wn", 0.0, 100.0, "rad/s"),
    open_closed("roll_library.zeta", 0.0, 10.0, ""),
    open_closed("roll_library.gust_tau", 0.0, 100.0, "s"),
    closed("roll_library.gust_std_deg", 0.0, 1000.0, "deg/s^2"),
    // Finer steps only cost synthesis time: Ts / 1e-4 s steps per trajectory.
    closed("roll_library.integration_dt", 1e-4, 0.05, "s"),
    closed("roll_library.grid_dt", 1e-3, 0.05, "s"),
    open_closed("roll_library.settle_tol_deg", 0.0, 90.0, "deg"),
    // Ground vehicles: up to 2 g of acceleration and 250 km/h.
    open_closed("target.accel_max", 0.0, 20.0, "m/s^2"),
    open_closed("target.v_min", 0.0, 70.0, "m/s"),
    open_closed("target.v_max", 0.0, 70.0, "m/s"),
    open_closed("target.turn_radius_min", 0.0, 1000.0, "m"),
    open_closed("target.turn_rate_max", 0.0, 10.0, "rad/s"),
    // A camera attitude error of up to 30 deg (1 sigma).
    open_closed("sensor.attitude_var_deg2", 0.0, 900.0, "deg^2"),
    open_closed("mesh.rho_mean", 0.0, 5000.0, "m"),
    open_closed("mesh.rho_std", 0.0, 5000.0, "m"),
    open_closed("mesh.truncation", 0.0, 10.0, "sigma"),
    closed("mesh.barrier_sigmas", 0.0, 10.0, "sigma"),
    closed("regression.lambda", 0.0, 1e6, ""),
    open_closed("evaluation.cost_threshold", 0.0, 1e9, "m^2"),
    // Transient start (x1, y1, psir1, r1, x2, y2, psir2, r2, v): within 10 km.
    closed("evaluation.transient_z0[0]", -1e4, 1e4, "m"),
    closed("evaluation.transient_z0[1]", -1e4, 1e4, "m"),
    closed("evaluation.transient_z0[2]", -360.0, 360.0, "deg"),
    open("evaluation.transient_z0[3]", -90.0, 90.0, "deg"),
    closed("evaluation.transient_z0[4]", -1e4, 1e4, "m"),
    closed("evaluation.transient_z0[5]", -1e4, 1e4, "m"),
    closed("evaluation.transient_z0[6]", -360.0, 360.0, "deg"),
    open("evaluation.transient_z0[7]", -90.0, 90.0, "deg"),
    open_closed("evaluation.transient_z0[8]", 0.0, 70.0, "m/s"),
    open_closed("uncoordinated.position_max", 0.0, 1e4, "m"),
    open_closed("uncoordinated.position_step", 0.0, 1e4, "m"),
    open_closed("uncoordinated.heading_step_deg", 0.0, 360.0, "deg"),
    open_closed("uncoordinated.speed_step", 0.0, 70.0, "m/s"),
    open_closed("standoff.radius", 0.0, 1e4, "m"),
    closed("standoff.phase_gain", 0.0, 100.0, ""),
    closed("standoff.max_radius_change", 0.0, 10.0, ""),
    open_closed("standoff.heading_gain", 0.0, 100.0, "1/s"),
];

impl Plausible {
    fn contains(&self, x: f64) -> bool {
        let above = if self.lo_open { x > self.lo } else { x >= self.lo };
        let below = if self.hi_open { x < self.hi } else { x <= self.hi };
        above && below
    }

    /// The entry for a path as errors name it (`uav.altitudes[1]`).
    pub fn of(path: &str) -> Option<&'static Plausible> {
        let base = path.split('[').next().unwrap_or(path);
        PLAUSIBLE
            .iter()
            .find(|p| p.field == path)
            .or_else(|| PLAUSIBLE.iter().find(|p| p.field == base))
    }
}

const PAPER_TOML: &str = include_str!("../../presets/paper.toml");
const QUICK_TOML: &str = include_str!("../../presets/quick.toml");

/// How a job's stored config names an imported roll library: by content
/// (`roll_library.file = "sha256:<hex>"`, see [`Config::with_library_content`]).
pub const LIBRARY_CONTENT_PREFIX: &str = "sha256:";

/// Names of the embedded presets.
pub const PRESETS: [&str; 2] = ["paper", "quick"];

/// Serde adapter that stores a [`Config`] as its TOML text inside binary
/// formats (policy files). Postcard is not self-describing, so a struct
/// field added to `Config` later (with a serde default) would make every
/// older file undecodable; TOML text keeps them readable.
pub mod as_toml {
    use super::Config;
    use serde::{Deserialize, Deserializer, Serializer};

    pub fn serialize<S: Serializer>(c: &Config, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_str(&c.to_toml())
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Config, D::Error> {
        let text = String::deserialize(d)?;
        Config::from_toml_str(&text, "embedded config").map_err(serde::de::Error::custom)
    }
}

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

    /// Parses and validates TOML text; `origin` names the source in errors.
    /// A config as stored bytes (a file, a job's config blob): strict
    /// UTF-8, then [`from_toml_str`](Self::from_toml_str); errors name
    /// `origin`. The one way every reader of a stored config decodes it.
    pub fn from_toml_bytes(bytes: Vec<u8>, origin: &str) -> Result<Self, ConfigError> {
        let text = String::from_utf8(bytes).map_err(|e| ConfigError::Io {
            path: origin.to_string(),
            source: std::io::Error::new(std::io::ErrorKind::InvalidData, format!("not UTF-8 text: {e}")),
        })?;
        Self::from_toml_str(&text, origin)
    }

    pub fn from_toml_str(text: &str, origin: &str) -> Result<Self, ConfigError> {
        let cfg: Config = toml::from_str(text).map_err(|e| ConfigError::Parse {
            path: origin.to_string(),
            source: Box::new(e),
        })?;
        cfg.validate()?;
        Ok(cfg)
    }

    /// Reads, parses and validates a TOML file. A relative
    /// `roll_library.file` is resolved against the file's directory (not
    /// the working directory) and stored as an absolute path.
    pub fn from_file(path: &Path) -> Result<Self, ConfigError> {
        let io = |e| ConfigError::Io {
            path: path.display().to_string(),
            source: e,
        };
        // Bounded, so a wrong path (`/dev/zero`, a disk image) fails at once.
        let mut bytes = Vec::new();
        std::io::Read::read_to_end(
            &mut std::io::Read::take(std::fs::File::open(path).map_err(io)?, MAX_CONFIG_BYTES + 1),
            &mut bytes,
        )
        .map_err(io)?;
        if bytes.len() as u64 > MAX_CONFIG_BYTES {
            return Err(io(std::io::Error::other(format!(
                "larger than {MAX_CONFIG_BYTES} bytes: not a Tandem config (they are a few KB)"
            ))));
        }
        let mut cfg = Self::from_toml_bytes(bytes, &path.display().to_string())?;
        if let Some(file) = &cfg.roll_library.file {
            if Path::new(file).is_relative() && !file.starts_with(LIBRARY_CONTENT_PREFIX) {
                let dir = path.parent().unwrap_or(Path::new(""));
                let resolved = std::path::absolute(dir.join(file)).map_err(io)?;
                let resolved = resolved.to_str().ok_or_else(|| {
                    invalid(
                        "roll_library.file",
                        format!("`{file}` resolved against the config's directory is not UTF-8"),
                    )
                })?;
                cfg.roll_library.file = Some(resolved.to_string());
            }
        }
        Ok(cfg)
    }

    /// The config as a job stores, hashes and digests it: an imported roll
    /// library is named by its content hash (`sha256:<hex>`) instead of the
    /// path it was read from, so one library behind two paths is one job.
    /// A config without `roll_library.file` is returned unchanged.
    pub fn with_library_content(&self, content_hash: &str) -> Config {
        let mut c = self.clone();
        if c.roll_library.file.is_some() {
            c.roll_library.file = Some(format!("{LIBRARY_CONTENT_PREFIX}{content_hash}"));
        }
        c
    }

    /// The resolved configuration as TOML (round-trips through `from_toml_str`).
    pub fn to_toml(&self) -> String {
        // Serialising plain data structs to TOML cannot fail: no maps with
        // non-string keys, no NaN-only constraints.
        toml::to_string_pretty(self).unwrap_or_else(|e| format!("# cannot serialise config: {e}\n"))
    }

    /// Every floating-point field with its TOML path (arrays element-wise).
    fn float_fields(&self) -> Vec<(String, f64)> {
        let mut v: Vec<(String, f64)> = Vec::new();
        let mut one = |name: &str, x: f64| v.push((name.to_string(), x));
        one("timing.ts", self.timing.ts);
        let u = &self.uav;
        one("uav.gravity", u.gravity);
        one("uav.airspeed_mean", u.airspeed_mean);
        one("uav.airspeed_std", u.airspeed_std);
        one("uav.roll_step_deg", u.roll_step_deg);
        let r = &self.roll_library;
        one("roll_library.gust_tau", r.gust_tau);
        one("roll_library.gust_std_deg", r.gust_std_deg);
        one("roll_library.integration_dt", r.integration_dt);
        one("roll_library.grid_dt", r.grid_dt);
        one("roll_library.settle_tol_deg", r.settle_tol_deg);
        let g = &self.target;
        one("target.accel_max", g.accel_max);
        one("target.v_min", g.v_min);
        one("target.v_max", g.v_max);
        one("target.turn_radius_min", g.turn_radius_min);
        one("target.turn_rate_max", g.turn_rate_max);
        one("sensor.attitude_var_deg2", self.sensor.attitude_var_deg2);
        let m = &self.mesh;
        one("mesh.rho_mean", m.rho_mean);
        one("mesh.rho_std", m.rho_std);
        one("mesh.truncation", m.truncation);
        one("mesh.barrier_sigmas", m.barrier_sigmas);
        one("regression.lambda", self.regression.lambda);
        one("evaluation.cost_threshold", self.evaluation.cost_threshold);
        let n = &self.uncoordinated;
        one("uncoordinated.position_max", n.position_max);
        one("uncoordinated.position_step", n.position_step);
        one("uncoordinated.heading_step_deg", n.heading_step_deg);
        one("uncoordinated.speed_step", n.speed_step);
        let st = &self.standoff;
        if let Some(x) = st.radius {
            one("standoff.radius", x);
        }
        one("standoff.phase_gain", st.phase_gain);
        one("standoff.max_radius_change", st.max_radius_change);
        one("standoff.heading_gain", st.heading_gain);
        let arrays: [(&str, &[f64]); 5] = [
            ("uav.roll_set_deg", &u.roll_set_deg),
            ("uav.altitudes", &u.altitudes),
            ("roll_library.wn", &r.wn),
            ("roll_library.zeta", &r.zeta),
            ("evaluation.transient_z0", &self.evaluation.transient_z0),
        ];
        for (name, xs) in arrays {
            for (i, &x) in xs.iter().enumerate() {
                v.push((format!("{name}[{i}]"), x));
            }
        }
        v
    }

    /// Every floating-point field inside its [`PLAUSIBLE`] range.
    fn check_plausible(&self) -> Result<(), ConfigError> {
        for (field, x) in self.float_fields() {
            finite(&field, x)?;
            let Some(p) = Plausible::of(&field) else {
                // Unreachable: a test ties the table to every float field.
                continue;
            };
            if !p.contains(x) {
                return Err(invalid(
                    &field,
                    format!("{} is outside the plausible range {p}", show(x)),
                ));
            }
        }
        Ok(())
    }

    /// Checks every rule SPEC implies; the first violation is returned.
    pub fn validate(&self) -> Result<(), ConfigError> {
        self.check_plausible()?;
        let t = &self.timing;
        positive("timing.ts", t.ts)?;
        if t.horizon == 0 {
            return Err(invalid("timing.horizon", "must be at least 1 step"));
        }

        let u = &self.uav;
        positive("uav.gravity", u.gravity)?;
        positive("uav.airspeed_mean", u.airspeed_mean)?;
        non_negative("uav.airspeed_std", u.airspeed_std)?;
        // The triangle's support must stay away from zero airspeed: g/s blows up.
        let s_lo = u.airspeed_mean - u.airspeed_std * 6f64.sqrt();
        if s_lo <= 0.0 {
            return Err(invalid(
                "uav.airspeed_std",
                format!("airspeed support mu_s - sigma_s*sqrt(6) = {s_lo} m/s must be positive"),
            ));
        }
        positive("uav.roll_step_deg", u.roll_step_deg)?;
        validate_roll_set(&u.roll_set_deg, u.roll_step_deg)?;
        for (i, h) in u.altitudes.iter().enumerate() {
            positive(&format!("uav.altitudes[{i}]"), *h)?;
        }

        let r = &self.roll_library;
        if let Some(f) = &r.file {
            if f.trim().is_empty() {
                return Err(invalid("roll_library.file", "must be a non-empty path"));
            }
        }
        if r.trajectories == 0 {
            return Err(invalid("roll_library.trajectories", "must be at least 1"));
        }
        range("roll_library.wn", r.wn, true)?;
        range("roll_library.zeta", r.zeta, true)?;
        positive("roll_library.gust_tau", r.gust_tau)?;
        non_negative("roll_library.gust_std_deg", r.gust_std_deg)?;
        positive("roll_library.integration_dt", r.integration_dt)?;
        positive("roll_library.grid_dt", r.grid_dt)?;
        if r.grid_dt > 0.05 + 1e-12 {
            return Err(invalid(
                "roll_library.grid_dt",
                "must be at most 0.05 s (SPEC 2.1)",
            ));
        }
        if !divides(r.grid_dt, t.ts) {
            return Err(invalid(
                "roll_library.grid_dt",
                format!("must divide timing.ts = {} s into whole steps", t.ts),
            ));
        }
        if !divides(r.integration_dt, r.grid_dt) {
            return Err(invalid(
                "roll_library.integration_dt",
                format!(
                    "must divide roll_library.grid_dt = {} s into whole steps",
                    r.grid_dt
                ),
            ));
        }
        positive("roll_library.settle_tol_deg", r.settle_tol_deg)?;

        let g = &self.target;
        positive("target.accel_max", g.accel_max)?;
        positive("target.v_min", g.v_min)?;
        finite("target.v_max", g.v_max)?;
        if g.v_min >= g.v_max {
            return Err(invalid(
                "target.v_min",
                format!("must be below target.v_max ({} >= {})", g.v_min, g.v_max),
            ));
        }
        positive("target.turn_radius_min", g.turn_radius_min)?;
        positive("target.turn_rate_max", g.turn_rate_max)?;

        non_negative("sensor.attitude_var_deg2", self.sensor.attitude_var_deg2)?;
        if self.sensor.attitude_var_deg2 == 0.0 {
            return Err(invalid(
                "sensor.attitude_var_deg2",
                "must be positive (a perfect camera makes the fused cost zero)",
            ));
        }

        let m = &self.mesh;
        positive("mesh.rho_mean", m.rho_mean)?;
        positive("mesh.rho_std", m.rho_std)?;
        positive("mesh.truncation", m.truncation)?;
        non_negative("mesh.barrier_sigmas", m.barrier_sigmas)?;

        let p = &self.partition;
        for (i, &l) in p.cells.iter().enumerate() {
            if l == 0 {
                return Err(invalid(&format!("partition.cells[{i}]"), "must be at least 1"));
            }
        }
        for i in [0usize, 1, 3, 4] {
            if p.cells[i] > 2 {
                return Err(invalid(
                    &format!("partition.cells[{i}]"),
                    "position coordinates are split by sign: 1 or 2 cells",
                ));
            }
        }
        if p.points_per_cell < 37 {
            return Err(invalid(
                "partition.points_per_cell",
                "must exceed the 36 basis coefficients (SPEC recommends >= 100 per coefficient)",
            ));
        }

        let reg = &self.regression;
        non_negative("regression.lambda", reg.lambda)?;
        // Symmetry reductions act on quadrants: they need every position sign split.
        if reg.symmetry != Symmetry::None && [0usize, 1, 3, 4].iter().any(|&i| p.cells[i] != 2) {
            return Err(invalid(
                "regression.symmetry",
                "`paper` and `exact` need partition.cells = 2 for x1, y1, x2, y2 (quadrant splits); use `none`",
            ));
        }

        if let Some(d) = &reg.decoupled_values {
            let ok = match d.strip_prefix(LIBRARY_CONTENT_PREFIX) {
                Some(h) => h.len() == 64 && h.bytes().all(|b| b.is_ascii_hexdigit()),
                None => !d.is_empty() && !d.contains(char::is_whitespace),
            };
            if !ok {
                return Err(invalid(
                    "regression.decoupled_values",
                    format!("`{d}` is neither an uncoordinated job name nor `sha256:` and 64 hex digits"),
                ));
            }
        }

        let e = &self.evaluation;
        if e.runs == 0 {
            return Err(invalid("evaluation.runs", "must be at least 1"));
        }
        if e.warmup >= e.steps {
            return Err(invalid(
                "evaluation.warmup",
                format!("must be below evaluation.steps ({} >= {})", e.warmup, e.steps),
            ));
        }
        positive("evaluation.cost_threshold", e.cost_threshold)?;
        for (i, x) in e.transient_z0.iter().enumerate() {
            finite(&format!("evaluation.transient_z0[{i}]"), *x)?;
        }
        for (i, idx) in [(3usize, "r1"), (7, "r2")] {
            let r = e.transient_z0[i];
            if !u.roll_set_deg.iter().any(|c| (c - r).abs() < 1e-9) {
                return Err(invalid(
                    &format!("evaluation.transient_z0[{i}]"),
                    format!("roll {idx} = {r} deg is not in uav.roll_set_deg"),
                ));
            }
        }
        let v0 = e.transient_z0[8];
        if v0 < g.v_min || v0 > g.v_max {
            return Err(invalid(
                "evaluation.transient_z0[8]",
                format!("target speed {v0} outside [target.v_min, target.v_max]"),
            ));
        }
        if e.transient_runs == 0 {
            return Err(invalid("evaluation.transient_runs", "must be at least 1"));
        }
        self.uncoordinated.validate(g, u.roll_set_deg.len())?;
        if e.greedy_samples == 0 {
            return Err(invalid("evaluation.greedy_samples", "must be at least 1"));
        }
        self.standoff.validate()?;
        Ok(())
    }

    /// The model fields (vehicles, roll library, `Ts`, target, sensor) in
    /// which `self` and `other` differ, as [`Config::diff`] words them: a
    /// baseline or feature source must share these with the job it serves.
    pub fn model_differences(&self, other: &Config) -> Vec<String> {
        const MODEL_FIELDS: &[&str] = &["uav.", "roll_library.", "timing.ts", "target.", "sensor."];
        self.diff(other)
            .into_iter()
            .filter(|d| MODEL_FIELDS.iter().any(|f| d.starts_with(f)))
            .collect()
    }

    /// The fields whose values differ, as `field: old -> new` with dotted
    /// TOML paths (what a refused resume reports).
    pub fn diff(&self, other: &Config) -> Vec<String> {
        fn flatten(prefix: &str, v: &toml::Value, out: &mut std::collections::BTreeMap<String, String>) {
            match v {
                toml::Value::Table(t) => {
                    for (k, v) in t {
                        let key = if prefix.is_empty() {
                            k.clone()
                        } else {
                            format!("{prefix}.{k}")
                        };
                        flatten(&key, v, out);
                    }
                }
                other => {
                    out.insert(prefix.to_string(), other.to_string());
                }
            }
        }
        let table = |c: &Config| {
            let mut m = std::collections::BTreeMap::new();
            if let Ok(v) = toml::Value::try_from(c) {
                flatten("", &v, &mut m);
            }
            m
        };
        let (a, b) = (table(self), table(other));
        let keys: std::collections::BTreeSet<&String> = a.keys().chain(b.keys()).collect();
        keys.into_iter()
            .filter(|k| a.get(*k) != b.get(*k))
            .map(|k| {
                let show = |m: &std::collections::BTreeMap<String, String>| {
                    m.get(k).cloned().unwrap_or_else(|| "(unset)".into())
                };
                format!("{k}: {} -> {}", show(&a), show(&b))
            })
            .collect()
    }

    /// `sigma_theta^2` in rad^2.
    pub fn attitude_var_rad2(&self) -> f64 {
        self.sensor.attitude_var_deg2 * (std::f64::consts::PI / 180.0).powi(2)
    }

    /// Barrier radius `mu_rho + barrier_sigmas * sigma_rho`, m.
    pub fn barrier_radius(&self) -> f64 {
        self.mesh.rho_mean + self.mesh.barrier_sigmas * self.mesh.rho_std
    }

    /// Horizon of the uncoordinated baseline: its own field, else `timing.horizon`.
    pub fn uncoordinated_horizon(&self) -> usize {
        self.uncoordinated.horizon.unwrap_or(self.timing.horizon)
    }
}

fn finite(field: &str, x: f64) -> Result<(), ConfigError> {
    if x.is_finite() {
        Ok(())
    } else {
        Err(invalid(field, format!("must be a finite number, got {x}")))
    }
}

fn positive(field: &str, x: f64) -> Result<(), ConfigError> {
    finite(field, x)?;
    if x > 0.0 {
        Ok(())
    } else {
        Err(invalid(field, format!("must be positive, got {x}")))
    }
}

fn non_negative(field: &str, x: f64) -> Result<(), ConfigError> {
    finite(field, x)?;
    if x >= 0.0 {
        Ok(())
    } else {
        Err(invalid(field, format!("must not be negative, got {x}")))
    }
}

fn range(field: &str, r: [f64; 2], strictly_positive: bool) -> Result<(), ConfigError> {
    finite(field, r[0])?;
    finite(field, r[1])?;
    if r[0] > r[1] {
        return Err(invalid(
            field,
            format!("lower bound {} exceeds upper bound {}", r[0], r[1]),
        ));
    }
    if strictly_positive && r[0] <= 0.0 {
        return Err(invalid(
            field,
            format!("must be positive, got lower bound {}", r[0]),
        ));
    }
    Ok(())
}

/// True when `whole / part` is (numerically) a positive integer.
fn divides(part: f64, whole: f64) -> bool {
    let n = whole / part;
    n >= 1.0 - 1e-9 && (n - n.round()).abs() < 1e-6
}

fn validate_roll_set(set: &[f64], delta: f64) -> Result<(), ConfigError> {
    const F: &str = "uav.roll_set_deg";
    if set.is_empty() {
        return Err(invalid(F, "must not be empty"));
    }
    if set.len() > 64 {
        return Err(invalid(F, "at most 64 roll levels are supported"));
    }
    for (i, &c) in set.iter().enumerate() {
        finite(&format!("{F}[{i}]"), c)?;
        if c.abs() >= 90.0 {
            return Err(invalid(
                &format!("{F}[{i}]"),
                format!("|roll| must be below 90 deg, got {c}"),
            ));
        }
        let n = c / delta;
        if (n - n.round()).abs() > 1e-9 {
            return Err(invalid(
                &format!("{F}[{i}]"),
                format!("{c} deg is not a multiple of uav.roll_step_deg = {delta} deg"),
            ));
        }
    }
    for (i, w) in set.windows(2).enumerate() {
        if ((w[1] - w[0]) - delta).abs() > 1e-9 {
            return Err(invalid(
                F,
                format!(
                    "consecutive rolls must differ by uav.roll_step_deg = {delta} deg (elements {i} and {})",
                    i + 1
                ),
            ));
        }
    }
    // Reflection symmetry (SPEC 6) maps r to -r: the set must be symmetric.
    let n = set.len();
    for i in 0..n {
        if (set[i] + set[n - 1 - i]).abs() > 1e-9 {
            return Err(invalid(F, "must be symmetric about 0 (reflection maps r to -r)"));
        }
    }
    Ok(())
}

/// The uncoordinated baseline (SPEC 7): single-UAV grid Monte Carlo value
/// iteration. Speeds span `[target.v_min, target.v_max]`; relative
/// positions `[-position_max, position_max]` on both axes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct UncoordinatedConfig {
    /// Half-width of the relative-position grid, m; a multiple of `position_step`.
    pub position_max: f64,
    /// Position grid step, m.
    pub position_step: f64,
    /// Relative-heading grid step, deg; divides 360.
    pub heading_step_deg: f64,
    /// Target-speed grid step, m/s; divides `target.v_max - target.v_min`.
    pub speed_step: f64,
    /// Sampled successors `N_s` averaged per (grid state, action).
    pub samples: usize,
    /// Horizon in steps; absent means `timing.horizon` (SPEC 7: same K).
    #[serde(default)]
    pub horizon: Option<usize>,
    /// Grid states per task of the distributed job.
    pub chunk_states: usize,
}

impl Default for UncoordinatedConfig {
    /// The paper's grid (SPEC 7).
    fn default() -> Self {
        UncoordinatedConfig {
            position_max: 225.0,
            position_step: 5.0,
            heading_step_deg: 15.0,
            speed_step: 0.5,
            samples: 1000,
            horizon: None,
            chunk_states: 65536,
        }
    }
}

/// Largest position grid side: keeps grid-unit rounding exact in `f32`
/// (the solver's hot loop) with a wide margin.
pub const UNCOORDINATED_MAX_SIDE: usize = 4097;
/// Largest grid: state indices are `u32` and a value table is 4 bytes a state.
pub const UNCOORDINATED_MAX_STATES: u64 = 1 << 30;

impl UncoordinatedConfig {
    /// Grid points per axis: `(position_side, headings, speeds)`, for a
    /// section that passed validation.
    pub fn grid_sizes(&self, target: &TargetConfig) -> (usize, usize, usize) {
        // Saturating (the casts saturate too): `validate` calls this on
        // unchecked steps and refuses the sizes after.
        let side = ((self.position_max / self.position_step).round() as usize)
            .saturating_mul(2)
            .saturating_add(1);
        let headings = (360.0 / self.heading_step_deg).round() as usize;
        let speeds = (((target.v_max - target.v_min) / self.speed_step).round() as usize).saturating_add(1);
        (side, headings, speeds)
    }

    fn validate(&self, target: &TargetConfig, rolls: usize) -> Result<(), ConfigError> {
        positive("uncoordinated.position_max", self.position_max)?;
        positive("uncoordinated.position_step", self.position_step)?;
        if !divides(self.position_step, self.position_max) {
            return Err(invalid(
                "uncoordinated.position_step",
                format!(
                    "must divide uncoordinated.position_max = {} m into whole steps",
                    self.position_max
                ),
            ));
        }
        if 2.0 * (self.position_max / self.position_step).round() + 1.0 > UNCOORDINATED_MAX_SIDE as f64 {
            return Err(invalid(
                "uncoordinated.position_step",
                format!("at most {UNCOORDINATED_MAX_SIDE} grid points per axis"),
            ));
        }
        positive("uncoordinated.heading_step_deg", self.heading_step_deg)?;
        if self.heading_step_deg > 360.0 || !divides(self.heading_step_deg, 360.0) {
            return Err(invalid(
                "uncoordinated.heading_step_deg",
                "must divide 360 deg into whole steps",
            ));
        }
        positive("uncoordinated.speed_step", self.speed_step)?;
        if !divides(self.speed_step, target.v_max - target.v_min) {
            return Err(invalid(
                "uncoordinated.speed_step",
                format!(
                    "must divide target.v_max - target.v_min = {} m/s into whole steps",
                    target.v_max - target.v_min
                ),
            ));
        }
        if self.samples == 0 {
            return Err(invalid("uncoordinated.samples", "must be at least 1"));
        }
        if self.horizon == Some(0) {
            return Err(invalid("uncoordinated.horizon", "must be at least 1 step"));
        }
        if self.chunk_states == 0 {
            return Err(invalid("uncoordinated.chunk_states", "must be at least 1"));
        }
        let (side, headings, speeds) = self.grid_sizes(target);
        // Saturating: absurd steps or speed ranges must fail the check
        // below, not overflow.
        let states = [side, side, headings, speeds, rolls]
            .iter()
            .fold(1u64, |a, &n| a.saturating_mul(n as u64));
        if states > UNCOORDINATED_MAX_STATES {
            return Err(invalid(
                "uncoordinated.position_step",
                format!(
                    "the grid would have up to {states} states ({side}^2 positions x {headings} headings x {speeds} speeds x rolls); at most {UNCOORDINATED_MAX_STATES}"
                ),
            ));
        }
        Ok(())
    }
}

fn default_greedy_samples() -> usize {
    16
}

/// The standoff baseline's guidance parameters (SPEC 7, see
/// `tandem::standoff` for the law they enter).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StandoffConfig {
    /// A fixed standoff radius `rho_s`, m. Absent: the minimum feasible
    /// radius `(v + mu_s)^2 / (g tan(phi_max))` of SPEC 7 at the current
    /// target speed `v`.
    #[serde(default)]
    pub radius: Option<f64>,
    /// Relative radius change per radian of orbital-phase error.
    pub phase_gain: f64,
    /// Bound on the relative radius change of the phase controller.
    pub max_radius_change: f64,
    /// Heading-error feedback gain of the guidance law, 1/s.
    pub heading_gain: f64,
}

impl Default for StandoffConfig {
    fn default() -> Self {
        StandoffConfig {
            radius: None,
            phase_gain: 0.3,
            max_radius_change: 0.3,
            heading_gain: 0.5,
        }
    }
}

impl StandoffConfig {
    fn validate(&self) -> Result<(), ConfigError> {
        if let Some(r) = self.radius {
            positive("standoff.radius", r)?;
        }
        non_negative("standoff.phase_gain", self.phase_gain)?;
        non_negative("standoff.max_radius_change", self.max_radius_change)?;
        positive("standoff.heading_gain", self.heading_gain)?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn paper() -> Config {
        Config::preset("paper").expect("paper preset is valid")
    }

    fn expect_field(cfg: &Config, field: &str) {
        match cfg.validate() {
            Err(ConfigError::Invalid { field: f, .. }) => assert_eq!(f, field),
            other => panic!("expected error on {field}, got {other:?}"),
        }
    }

    #[test]
    fn presets_are_valid_and_roundtrip() {
        for name in PRESETS {
            let c = Config::preset(name).unwrap();
            let back = Config::from_toml_str(&c.to_toml(), "roundtrip").unwrap();
            assert_eq!(c, back);
        }
    }

    #[test]
    fn paper_preset_matches_spec() {
        let c = paper();
        assert_eq!(c.timing.ts, 2.0);
        assert_eq!(c.timing.horizon, 15);
        assert_eq!(c.uav.roll_set_deg, vec![-30.0, -15.0, 0.0, 15.0, 30.0]);
        assert_eq!(c.uav.altitudes, [40.0, 45.0]);
        assert_eq!(c.partition.cells, [2, 2, 4, 2, 2, 4, 2]);
        assert_eq!(c.partition.points_per_cell, 10_000);
        assert_eq!(c.regression.lambda, 3.0);
        assert_eq!(c.regression.symmetry, Symmetry::Paper);
        assert_eq!(c.roll_library.trajectories, 100);
    }

    #[test]
    fn rejects_impossible_values() {
        let mut c = paper();
        c.timing.ts = 0.0;
        expect_field(&c, "timing.ts");

        let mut c = paper();
        c.target.v_min = 13.0;
        expect_field(&c, "target.v_min");

        let mut c = paper();
        c.uav.roll_set_deg.clear();
        expect_field(&c, "uav.roll_set_deg");

        let mut c = paper();
        c.uav.roll_step_deg = 10.0; // -30 is a multiple of 10, -15 is not
        expect_field(&c, "uav.roll_set_deg[1]");

        let mut c = paper();
        c.uav.roll_set_deg = vec![-30.0, 0.0, 30.0];
        expect_field(&c, "uav.roll_set_deg");

        let mut c = paper();
        c.uav.roll_set_deg = vec![-15.0, 0.0, 15.0, 30.0];
        expect_field(&c, "uav.roll_set_deg");

        let mut c = paper();
        c.sensor.attitude_var_deg2 = -1.0;
        expect_field(&c, "sensor.attitude_var_deg2");

        let mut c = paper();
        c.uav.airspeed_std = -0.1;
        expect_field(&c, "uav.airspeed_std");

        let mut c = paper();
        c.uav.altitudes[1] = 0.0;
        expect_field(&c, "uav.altitudes[1]");

        let mut c = paper();
        c.roll_library.grid_dt = 0.3;
        expect_field(&c, "roll_library.grid_dt");

        let mut c = paper();
        c.partition.cells[0] = 3;
        expect_field(&c, "partition.cells[0]");

        let mut c = paper();
        c.evaluation.warmup = c.evaluation.steps;
        expect_field(&c, "evaluation.warmup");

        let mut c = paper();
        c.partition.cells[4] = 1;
        expect_field(&c, "regression.symmetry");
        c.regression.symmetry = Symmetry::None;
        assert!(c.validate().is_ok());

        let mut c = paper();
        c.mesh.rho_std = f64::NAN;
        expect_field(&c, "mesh.rho_std");

        let mut c = paper();
        c.evaluation.greedy_samples = 0;
        expect_field(&c, "evaluation.greedy_samples");

        let mut c = paper();
        c.standoff.radius = Some(-5.0);
        expect_field(&c, "standoff.radius");

        let mut c = paper();
        c.standoff.heading_gain = 0.0;
        expect_field(&c, "standoff.heading_gain");
    }

    #[test]
    fn diff_names_dotted_fields() {
        let a = paper();
        let mut b = paper();
        b.seed = 1;
        b.uav.altitudes[1] = 50.0;
        let d = a.diff(&b);
        assert_eq!(d.len(), 2, "{d:?}");
        assert!(d[0].starts_with("seed: 20240601 -> 1"), "{d:?}");
        assert!(d[1].starts_with("uav.altitudes:"), "{d:?}");
        assert!(a.diff(&a).is_empty());
    }

    #[test]
    fn configs_without_the_baseline_fields_get_their_defaults() {
        // Files written before `[standoff]` and `greedy_samples` existed.
        let full = paper().to_toml();
        let start = full.find("[standoff]").expect("the preset has [standoff]");
        let old = full[..start].replace("greedy_samples = 16\n", "");
        assert!(!old.contains("greedy_samples"), "{old}");
        let c = Config::from_toml_str(&old, "old.toml").unwrap();
        assert_eq!(c.standoff, StandoffConfig::default());
        assert_eq!(c.evaluation.greedy_samples, 16);
        assert_eq!(c, paper(), "the paper preset's values are the defaults");
    }

    #[test]
    fn unknown_fields_are_rejected_with_their_name() {
        let text = paper().to_toml().replace("seed =", "sede = 1\nseed =");
        let err = Config::from_toml_str(&text, "x.toml").unwrap_err().to_string();
        assert!(err.contains("sede"), "{err}");
    }

    fn rule_of(cfg: &Config, field: &str) -> String {
        match cfg.validate() {
            Err(ConfigError::Invalid { field: f, rule }) if f == field => rule,
            other => panic!("expected error on {field}, got {other:?}"),
        }
    }

    #[test]
    fn absurd_finite_values_are_refused_with_field_value_and_range() {
        // Each of these trained (or failed late, inside a task) before.
        type Edit = fn(&mut Config);
        let cases: Vec<(&str, Edit)> = vec![
            ("uav.altitudes[0]", |c| c.uav.altitudes[0] = 1e300),
            ("uav.airspeed_mean", |c| c.uav.airspeed_mean = 1e308),
            ("uav.gravity", |c| c.uav.gravity = 1e6),
            ("timing.ts", |c| c.timing.ts = 1e9),
            ("roll_library.wn[1]", |c| c.roll_library.wn[1] = 1e12),
            ("roll_library.gust_tau", |c| c.roll_library.gust_tau = 1e30),
            ("target.v_max", |c| c.target.v_max = 1e200),
            ("target.turn_radius_min", |c| c.target.turn_radius_min = 1e20),
            ("sensor.attitude_var_deg2", |c| c.sensor.attitude_var_deg2 = 1e100),
            ("mesh.rho_mean", |c| c.mesh.rho_mean = 1e250),
            ("evaluation.transient_z0[4]", |c| {
                c.evaluation.transient_z0[4] = -1e300
            }),
            ("uncoordinated.position_max", |c| {
                c.uncoordinated.position_max = 1e300;
                c.uncoordinated.position_step = 1e298;
            }),
            ("standoff.radius", |c| c.standoff.radius = Some(1e300)),
        ];
        for (field, edit) in cases {
            let mut c = paper();
            edit(&mut c);
            let rule = rule_of(&c, field);
            let range = PLAUSIBLE
                .iter()
                .find(|p| field.starts_with(p.field))
                .expect("a range for the field")
                .to_string();
            assert!(
                rule.contains("outside the plausible range") && rule.contains(&range),
                "{field}: {rule}"
            );
        }
        // Through TOML, as a user writes it: the message names the path and value.
        let text = paper()
            .to_toml()
            .replace("altitudes = [\n    40.0,", "altitudes = [\n    1e300,");
        assert!(text.contains("1e300"), "{text}");
        let e = Config::from_toml_str(&text, "x.toml").unwrap_err().to_string();
        assert!(
            e.contains("uav.altitudes[0]") && e.contains("1e300") && e.contains("(0, 5000] m"),
            "{e}"
        );
    }

    #[test]
    fn every_float_field_has_a_plausible_range() {
        // Integer fields are sizes (counts of steps, cells, runs): bounded
        // by the work they ask for, not by physics.
        fn floats(prefix: &str, v: &toml::Value, out: &mut Vec<String>) {
            match v {
                toml::Value::Table(t) => {
                    for (k, v) in t {
                        let key = if prefix.is_empty() {
                            k.clone()
                        } else {
                            format!("{prefix}.{k}")
                        };
                        floats(&key, v, out);
                    }
                }
                toml::Value::Array(a) => a.iter().for_each(|v| floats(prefix, v, out)),
                toml::Value::Float(_) => out.push(prefix.to_string()),
                _ => {}
            }
        }
        let mut c = paper();
        c.standoff.radius = Some(100.0); // optional fields present too
        let mut fields = Vec::new();
        floats("", &toml::Value::try_from(&c).unwrap(), &mut fields);
        for f in fields {
            assert!(
                PLAUSIBLE
                    .iter()
                    .any(|p| p.field == f || p.field.starts_with(&format!("{f}["))),
                "no plausible range for {f}"
            );
        }
        // And every entry names a field the check visits.
        let visited: Vec<String> = c.float_fields().into_iter().map(|(f, _)| f).collect();
        for p in PLAUSIBLE {
            assert!(
                visited
                    .iter()
                    .any(|f| Plausible::of(f).is_some_and(|q| q.field == p.field)),
                "{} is never checked",
                p.field
            );
        }
        // And every preset lies inside them.
        for name in PRESETS {
            Config::preset(name).unwrap();
        }
    }

    #[test]
    fn config_files_are_read_bounded() {
        // Used to read `/dev/zero` forever.
        let e = Config::from_file(Path::new("/dev/zero")).unwrap_err().to_string();
        assert!(e.contains("/dev/zero") && e.contains("larger than"), "{e}");
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("bin.toml");
        std::fs::write(&p, [0xff, 0xfe, b'\n']).unwrap();
        let e = Config::from_file(&p).unwrap_err().to_string();
        assert!(e.contains("bin.toml") && e.contains("UTF-8"), "{e}");
    }

    #[test]
    fn relative_roll_library_file_resolves_from_the_config_directory() {
        let dir = tempfile::tempdir().unwrap();
        let sub = dir.path().join("sub");
        std::fs::create_dir(&sub).unwrap();
        let write = |name: &str, file: &str| {
            let text = paper().to_toml().replace(
                "[roll_library]\n",
                &format!("[roll_library]\nfile = \"{file}\"\n"),
            );
            let path = sub.join(name);
            std::fs::write(&path, text).unwrap();
            Config::from_file(&path).unwrap().roll_library.file.unwrap()
        };
        let want = std::path::absolute(sub.join("../lib/r.csv")).unwrap();
        assert_eq!(write("a.toml", "../lib/r.csv"), want.to_str().unwrap());
        assert_eq!(write("b.toml", "/abs/r.csv"), "/abs/r.csv");
        let marker = format!("{LIBRARY_CONTENT_PREFIX}00ff");
        assert_eq!(write("c.toml", &marker), marker);
        // The stored form names the library by content, whatever the path.
        let mut c = paper();
        c.roll_library.file = Some("x/y.csv".into());
        let mut d = paper();
        d.roll_library.file = Some("/elsewhere/y.csv".into());
        assert_eq!(c.with_library_content("ab"), d.with_library_content("ab"));
        assert_eq!(paper().with_library_content("ab"), paper());
    }
}
