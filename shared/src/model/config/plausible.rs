//! The plausible range of every floating-point field: the [`PLAUSIBLE`]
//! table and its entry type. Data apart from the rules that read it, so a
//! range can be looked up (and tested against the fields) on its own.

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
pub(super) fn show(x: f64) -> String {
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
///
/// [`Config::validate`]: super::Config::validate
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
    pub(super) fn contains(&self, x: f64) -> bool {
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
