//! The policy's domain from the aircraft (issue 30): the mesh radii
//! (`mesh.rho_mean`, `mesh.rho_std`, and with them the barrier and the
//! partition's outer boxes) and the uncoordinated grid's half-width
//! (`uncoordinated.position_max`), when a config leaves them out.
//!
//! SPEC 6's defaults (70 m, 35 m) and SPEC 7's grid (225 m) were sized for
//! the reference aircraft below; a faster aircraft or a shallower roll limit
//! flies wider, and with fixed radii its closed loop leaves the domain
//! (issue 30: 15% of ranges outside at 22 m/s). Derived values scale with
//! the radius of SPEC 7's standoff orbit at the mean target speed,
//! `r_s = (v_mean + mu_s)^2 / (g tan phi_max)`: it carries the airspeed,
//! the roll limit, gravity and the target's speeds, the quantities that set
//! how far a UAV swings around a moving target. At the reference aircraft
//! the scale is exactly 1 (the same expression on the same inputs), so
//! the presets, which leave the fields out, keep their configs and digests.
//! Values are rounded to 0.1 m (the grid's half-width up to whole steps),
//! and computed with `libm` (no platform maths), so the resolved config
//! is the same bits on every machine.

use super::sections::Config;

/// The aircraft SPEC 6's and 7's defaults were sized for: `(mu_s, g,
/// phi_max in deg, v_min, v_max)`.
pub const REFERENCE_AIRCRAFT: (f64, f64, f64, f64, f64) = (18.0, 9.81, 30.0, 4.5, 12.5);
/// The reference aircraft's `mesh.rho_mean`, `mesh.rho_std` and
/// `uncoordinated.position_max`, m (SPEC 6 and 7).
pub const REFERENCE_DOMAIN: (f64, f64, f64) = (70.0, 35.0, 225.0);

/// The fields a config may leave out to have them derived: `(section, key)`.
pub const DERIVED_FIELDS: [(&str, &str); 3] = [
    ("mesh", "rho_mean"),
    ("mesh", "rho_std"),
    ("uncoordinated", "position_max"),
];

/// The derived values of [`DERIVED_FIELDS`], in that order.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DerivedDomain {
    pub rho_mean: f64,
    pub rho_std: f64,
    pub position_max: f64,
}

/// `r_s` at the mean target speed, m.
fn standoff_radius(mu_s: f64, g: f64, phi_max_deg: f64, v_min: f64, v_max: f64) -> f64 {
    let v = 0.5 * (v_min + v_max);
    (v + mu_s) * (v + mu_s) / (g * libm::tan(phi_max_deg.to_radians()))
}

fn tenth(x: f64) -> f64 {
    (x * 10.0).round() / 10.0
}

impl Config {
    /// How much wider than the reference aircraft this one flies: the ratio
    /// of their standoff radii (exactly 1 for the reference).
    pub fn domain_scale(&self) -> f64 {
        let phi_max = self.uav.roll_set_deg.iter().fold(0.0f64, |m, r| m.max(r.abs()));
        let (mu, g, phi, lo, hi) = REFERENCE_AIRCRAFT;
        standoff_radius(
            self.uav.airspeed_mean,
            self.uav.gravity,
            phi_max,
            self.target.v_min,
            self.target.v_max,
        ) / standoff_radius(mu, g, phi, lo, hi)
    }

    /// What [`DERIVED_FIELDS`] are when a config leaves them out.
    pub fn derived_domain(&self) -> DerivedDomain {
        let f = self.domain_scale();
        let (rho_mean, rho_std, half) = REFERENCE_DOMAIN;
        let step = self.uncoordinated.position_step;
        let position_max = if step.is_finite() && step > 0.0 {
            // Whole steps (validation requires them); the slack absorbs the
            // rounding of an exact multiple.
            step * (half * f / step - 1e-9).ceil().max(1.0)
        } else {
            // The step's own check names it.
            tenth(half * f)
        };
        DerivedDomain {
            rho_mean: tenth(rho_mean * f),
            rho_std: tenth(rho_std * f),
            position_max,
        }
    }

    /// Sets the fields named in `absent` (indices into [`DERIVED_FIELDS`])
    /// to their derived values.
    pub(super) fn derive_absent(&mut self, absent: &[usize]) {
        let d = self.derived_domain();
        for &i in absent {
            match i {
                0 => self.mesh.rho_mean = d.rho_mean,
                1 => self.mesh.rho_std = d.rho_std,
                _ => self.uncoordinated.position_max = d.position_max,
            }
        }
    }

    /// The fields of [`DERIVED_FIELDS`] whose value is the derived one (a
    /// config written out for editing leaves them out, so they follow the
    /// aircraft when it is changed).
    pub fn fields_at_derived_values(&self) -> Vec<(&'static str, &'static str)> {
        let d = self.derived_domain();
        let have = [
            self.mesh.rho_mean,
            self.mesh.rho_std,
            self.uncoordinated.position_max,
        ];
        let want = [d.rho_mean, d.rho_std, d.position_max];
        DERIVED_FIELDS
            .iter()
            .zip(have.iter().zip(want))
            .filter(|(_, (h, w))| h.to_bits() == w.to_bits())
            .map(|(f, _)| *f)
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::config::PRESETS;

    fn preset(name: &str) -> Config {
        Config::preset(name).unwrap()
    }

    /// The presets leave the fields out and get exactly SPEC's numbers, so
    /// their configs (and digests) are the ones they had with the numbers
    /// written in.
    #[test]
    fn presets_derive_the_reference_domain_exactly() {
        for name in PRESETS {
            let c = preset(name);
            assert_eq!(c.domain_scale().to_bits(), 1f64.to_bits(), "{name}");
            let (m, s, p) = REFERENCE_DOMAIN;
            assert_eq!(
                (c.mesh.rho_mean, c.mesh.rho_std, c.uncoordinated.position_max),
                (m, s, p),
                "{name}"
            );
            assert!(
                c.to_toml().contains("rho_mean = 70.0\nrho_std = 35.0\n"),
                "{name}"
            );
        }
    }

    /// Changing the aircraft in the text a user edits (`config show`) moves
    /// the domain; a value written in stays; the edited text reads back.
    #[test]
    fn the_domain_follows_the_aircraft_unless_set() {
        let c = preset("quick");
        let text = c.to_toml_for_editing();
        assert!(text.contains("# rho_mean = 70.0  # derived"), "{text}");
        assert_eq!(Config::from_toml_str(&text, "t").unwrap(), c);
        let fast = text.replace("airspeed_mean = 18.0", "airspeed_mean = 22.0");
        let f = Config::from_toml_str(&fast, "t").unwrap();
        // ((8.5 + 22) / (8.5 + 18))^2 = 1.3248...
        assert_eq!((f.mesh.rho_mean, f.mesh.rho_std), (92.7, 46.4));
        assert_eq!(f.uncoordinated.position_max, 300.0); // 298.1 up to whole 15 m steps
                                                         // The resolved config is explicit: what a job stores reads back the
                                                         // same whatever the rule becomes.
        assert!(f.to_toml().contains("rho_mean = 92.7"));
        // A shallower roll limit flies wider too; a value set by hand stays.
        let set = fast.replace("# rho_mean = 70.0", "rho_mean = 80.0");
        let s = Config::from_toml_str(&set, "t").unwrap();
        assert_eq!((s.mesh.rho_mean, s.mesh.rho_std), (80.0, 46.4));
        assert!(!s.fields_at_derived_values().contains(&("mesh", "rho_mean")));
    }

    /// A config without an `[uncoordinated]` section derives its half-width
    /// over the section's default step.
    #[test]
    fn an_absent_uncoordinated_section_derives_its_half_width() {
        let c = preset("tiny");
        let mut t: toml::Table = toml::from_str(&c.to_toml()).unwrap();
        t.remove("uncoordinated");
        let text = toml::to_string(&t)
            .unwrap()
            .replace("airspeed_mean = 18.0", "airspeed_mean = 22.0");
        let f = Config::from_toml_str(&text, "t").unwrap();
        assert_eq!(f.uncoordinated.position_step, 5.0);
        assert_eq!(f.uncoordinated.position_max, 300.0);
    }
}
