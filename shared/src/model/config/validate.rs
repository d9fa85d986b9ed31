//! Validation that names the field and the rule it breaks: every integer
//! field against its size bound first (before any rule computes with it),
//! every float field against its plausible range, then the rules SPEC implies
//! (per section, roll set, grids dividing their spans). Separate from the
//! section structs so the data stays plain and the rules read in one place.

use super::bounds::{SizeBound, MAX_CELLS, MAX_HORIZON, MAX_MESH_POINTS};
use super::error::{invalid, ConfigError};
use super::plausible::{show, Plausible};
use super::sections::{
    Config, StandoffConfig, Symmetry, TargetConfig, UncoordinatedConfig, LIBRARY_CONTENT_PREFIX,
    UNCOORDINATED_MAX_SIDE, UNCOORDINATED_MAX_STATES,
};

impl Config {
    /// Every floating-point field with its TOML path (arrays element-wise).
    pub(super) fn float_fields(&self) -> Vec<(String, f64)> {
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

    /// Every integer field but `seed`, with its TOML path (arrays
    /// element-wise; optional fields when present).
    pub(super) fn size_fields(&self) -> Vec<(String, u64)> {
        let mut v: Vec<(String, u64)> = Vec::new();
        let mut one = |name: &str, x: usize| v.push((name.to_string(), x as u64));
        one("timing.horizon", self.timing.horizon);
        one("roll_library.trajectories", self.roll_library.trajectories);
        for (i, &n) in self.partition.cells.iter().enumerate() {
            one(&format!("partition.cells[{i}]"), n);
        }
        one("partition.points_per_cell", self.partition.points_per_cell);
        let e = &self.evaluation;
        one("evaluation.runs", e.runs);
        one("evaluation.steps", e.steps);
        one("evaluation.warmup", e.warmup);
        one("evaluation.transient_runs", e.transient_runs);
        one("evaluation.greedy_samples", e.greedy_samples);
        let n = &self.uncoordinated;
        one("uncoordinated.samples", n.samples);
        if let Some(h) = n.horizon {
            one("uncoordinated.horizon", h);
        }
        one("uncoordinated.chunk_states", n.chunk_states);
        if let Some(it) = &self.iteration {
            one("iteration.horizon", it.horizon);
        }
        v
    }

    /// Every integer field within its static bound ([`SIZES`]), and the
    /// products that size the mesh: checked before any rule computes
    /// with them, so nothing downstream allocates an absurd size.
    ///
    /// [`SIZES`]: super::SIZES
    pub(super) fn check_sizes(&self) -> Result<(), ConfigError> {
        for (field, x) in self.size_fields() {
            let Some(b) = SizeBound::of(&field) else {
                // Unreachable: a test ties the table to every integer field.
                continue;
            };
            if x > b.max {
                return Err(invalid(
                    &field,
                    format!("{x} is over the bound {} ({})", b.max, b.why),
                ));
            }
        }
        // Each factor is bounded above, so the products fit a u64.
        let cells: u64 = self.partition.cells.iter().map(|&n| n as u64).product();
        if cells > MAX_CELLS {
            return Err(invalid(
                "partition.cells",
                format!("{cells} cells in all, over the bound {MAX_CELLS}"),
            ));
        }
        let points = cells * self.partition.points_per_cell as u64;
        if points > MAX_MESH_POINTS {
            return Err(invalid(
                "partition.points_per_cell",
                format!(
                    "{cells} cells x {} points = {points} mesh points, over the bound {MAX_MESH_POINTS}",
                    self.partition.points_per_cell
                ),
            ));
        }
        Ok(())
    }

    /// Every floating-point field inside its [`PLAUSIBLE`] range.
    ///
    /// [`PLAUSIBLE`]: super::PLAUSIBLE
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
        self.check_sizes()?;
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
            job_reference("regression.decoupled_values", d)?;
        }

        if let Some(it) = &self.iteration {
            if it.horizon == 0 || it.horizon > MAX_ITERATION_HORIZON {
                return Err(invalid(
                    "iteration.horizon",
                    format!("must be 1 to {MAX_ITERATION_HORIZON} periods, got {}", it.horizon),
                ));
            }
            if t.horizon != 1 {
                return Err(invalid(
                    "timing.horizon",
                    format!(
                        "a policy-iteration job fits one stationary step: set it to 1, got {} (the paths' length is iteration.horizon)",
                        t.horizon
                    ),
                ));
            }
            job_reference("iteration.base", &it.base)?;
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
}

/// Periods per policy-iteration path: far beyond any useful look-ahead
/// (rollout's 10), low enough that a typo cannot ask for years of work.
pub const MAX_ITERATION_HORIZON: usize = MAX_HORIZON as usize;

/// An uncoordinated job named in a config: a job name, or the content
/// hash a job stores in its place.
fn job_reference(field: &str, d: &str) -> Result<(), ConfigError> {
    let ok = match d.strip_prefix(LIBRARY_CONTENT_PREFIX) {
        Some(h) => h.len() == 64 && h.bytes().all(|b| b.is_ascii_hexdigit()),
        None => !d.is_empty() && !d.contains(char::is_whitespace),
    };
    if ok {
        Ok(())
    } else {
        Err(invalid(
            field,
            format!("`{d}` is neither an uncoordinated job name nor `sha256:` and 64 hex digits"),
        ))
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

impl UncoordinatedConfig {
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
