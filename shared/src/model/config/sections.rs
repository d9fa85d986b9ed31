//! The sections of a job's configuration as serde structs: every number
//! of docs/model.md as a field with its unit, the section defaults, and the few
//! derived quantities the models read (`*_rad` conversions and the like).
//! Plain data: how a config is read, checked and compared lives apart.

use serde::{Deserialize, Serialize};

/// Every fixed-length array of the config with its length, as errors and
/// docs name it.
pub const FIXED_ARRAYS: &[(&str, usize)] = &[
    ("uav.altitudes", 2),
    ("roll_library.wn", 2),
    ("roll_library.zeta", 2),
    ("partition.cells", 7),
    ("evaluation.transient_z0", 9),
];

/// Fixed-length arrays read exactly, in both directions: serde's own
/// array impl stops after `N` elements and TOML let the rest go unread,
/// so `cells` with 8 entries loaded as its first 7 (and trained with that
/// config's digest). Read as a tuple, as serde's impl does, so binary
/// formats (postcard, no length prefix) keep their layout.
mod exact {
    use serde::de::{Deserialize, Deserializer, Error, IgnoredAny, SeqAccess, Visitor};
    use std::marker::PhantomData;

    struct Exact<T, const N: usize> {
        field: &'static str,
        item: PhantomData<T>,
    }

    impl<'de, T: Deserialize<'de> + Copy + Default, const N: usize> Visitor<'de> for Exact<T, N> {
        type Value = [T; N];

        fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
            write!(f, "`{}`: an array of exactly {N} values", self.field)
        }

        fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<[T; N], A::Error> {
            let wrong = |got: usize| {
                A::Error::custom(format!(
                    "`{}` must have exactly {N} values, got {got}",
                    self.field
                ))
            };
            let mut out = [T::default(); N];
            for (i, slot) in out.iter_mut().enumerate() {
                *slot = seq.next_element()?.ok_or_else(|| wrong(i))?;
            }
            let mut extra = 0;
            while seq.next_element::<IgnoredAny>()?.is_some() {
                extra += 1;
            }
            if extra > 0 {
                return Err(wrong(N + extra));
            }
            Ok(out)
        }
    }

    fn read<'de, D: Deserializer<'de>, T: Deserialize<'de> + Copy + Default, const N: usize>(
        d: D,
        field: &'static str,
    ) -> Result<[T; N], D::Error> {
        d.deserialize_tuple(
            N,
            Exact {
                field,
                item: PhantomData,
            },
        )
    }

    macro_rules! exact {
        ($name:ident, $t:ty, $n:literal, $field:literal) => {
            pub(super) fn $name<'de, D: Deserializer<'de>>(d: D) -> Result<[$t; $n], D::Error> {
                read(d, $field)
            }
        };
    }
    exact!(altitudes, f64, 2, "uav.altitudes");
    exact!(wn, f64, 2, "roll_library.wn");
    exact!(zeta, f64, 2, "roll_library.zeta");
    exact!(cells, usize, 7, "partition.cells");
    exact!(transient_z0, f64, 9, "evaluation.transient_z0");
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
    /// SPEC 7.2 approximate policy iteration: when present, the job fits
    /// one stationary `Q^pi(z, u)` from paths that apply `u` and then
    /// follow a base policy, instead of SPEC 6's backward pass. Left out
    /// of the TOML when absent, so existing configs and digests stand.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub iteration: Option<IterationConfig>,
}

/// One step of approximate policy iteration (SPEC 7.2): the target of
/// mesh point `z` and joint action `u` is the fused cost of `z`, of the
/// state `u` reaches, and of `horizon - 1` more periods under the base
/// policy: the decoupled policy of the uncoordinated job `base` (each UAV
/// the `argmin` of its own `Q_unc_0`). The job has one step
/// (`timing.horizon = 1`); its policy is `argmin_u` of the fit, flown at
/// every period like any policy's `mu_0`. Decoupled-value features
/// (`regression.decoupled_values`) are a separate choice; with them, they
/// are the first step's values too.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct IterationConfig {
    /// `H`: periods per path, the action's own included.
    pub horizon: usize,
    /// The base: an uncoordinated job's name in the same store; a job
    /// stores it as `sha256:<hex>`, the content hash of the base's tables.
    pub base: String,
}

impl IterationConfig {
    /// The content hash of the base's tables once resolved; `None` for a name.
    pub fn base_blob(&self) -> Option<&str> {
        self.base.strip_prefix(LIBRARY_CONTENT_PREFIX)
    }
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
    #[serde(deserialize_with = "exact::altitudes")]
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
    #[serde(deserialize_with = "exact::wn")]
    pub wn: [f64; 2],
    /// Damping range `zeta ~ U[lo, hi]`.
    #[serde(deserialize_with = "exact::zeta")]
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
    #[serde(deserialize_with = "exact::cells")]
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
    #[serde(deserialize_with = "exact::transient_z0")]
    pub transient_z0: [f64; 9],
    /// Transient runs.
    pub transient_runs: usize,
    /// Samples per action of the greedy baseline's one-step lookahead.
    #[serde(default = "default_greedy_samples")]
    pub greedy_samples: usize,
}

/// How a job's stored config names an imported roll library: by content
/// (`roll_library.file = "sha256:<hex>"`, see [`Config::with_library_content`]).
pub const LIBRARY_CONTENT_PREFIX: &str = "sha256:";

impl Config {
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
