//! Telemetry -> the policy's target-centric state.
//!
//! Positions arrive as WGS84 latitude/longitude and are mapped to local
//! metres (x east, y north) about an origin by the equirectangular
//! approximation: at the few hundred metres between the aircraft and the
//! target its error is far below a GPS fix's (about 1e-5 relative per
//! 100 m of offset from the origin's latitude).
//!
//! Freshness is judged by this process's own monotonic clock only: a fix's
//! age is the time since it *arrived here*. Senders' `time_boot_ms` /
//! `timestamp` are never compared with our clock (their boot times, drift
//! and reboots are unknown); they are only compared with the same sender's
//! previous value, so a fix repeated with an unchanged timestamp (a relay,
//! or a tracker re-sending its last estimate) does not count as new.

use std::time::Instant;
use tandem::{RollIndex, RollSet};

/// Mean Earth radius (IUGG), m.
pub const EARTH_RADIUS_M: f64 = 6_371_008.8;

/// Below this ground speed (m/s) a velocity gives no usable course.
pub const MIN_COURSE_SPEED: f64 = 1.0;

/// Local tangent frame about an origin (equirectangular).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Origin {
    lat0: f64,
    lon0: f64,
    cos_lat0: f64,
}

impl Origin {
    pub fn new(lat_deg: f64, lon_deg: f64) -> Self {
        Origin {
            lat0: lat_deg,
            lon0: lon_deg,
            cos_lat0: lat_deg.to_radians().cos(),
        }
    }

    /// (east, north) in metres.
    pub fn local(self, lat_deg: f64, lon_deg: f64) -> (f64, f64) {
        // Longitude difference wrapped so the antimeridian is no edge.
        let dlon = (lon_deg - self.lon0 + 540.0).rem_euclid(360.0) - 180.0;
        let east = dlon.to_radians() * EARTH_RADIUS_M * self.cos_lat0;
        let north = (lat_deg - self.lat0).to_radians() * EARTH_RADIUS_M;
        (east, north)
    }

    pub fn lat_lon(&self) -> (f64, f64) {
        (self.lat0, self.lon0)
    }
}

/// A position fix in SI units (from GLOBAL_POSITION_INT or FOLLOW_TARGET).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PositionFix {
    pub lat_deg: f64,
    pub lon_deg: f64,
    /// Altitude above mean sea level, m.
    pub alt_msl: f64,
    /// Ground velocity north and east, m/s.
    pub vn: f64,
    pub ve: f64,
    /// Compass heading (deg clockwise from north), when the sender has one.
    pub heading_deg: Option<f64>,
    /// The sender's own timestamp (ms), 0 when it has none.
    pub sender_ms: u64,
}

/// An attitude report (ATTITUDE), radians.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AttitudeFix {
    /// Positive = right wing down (MAVLink body FRD, the policy's sign).
    pub roll: f64,
    /// Clockwise from north.
    pub yaw: f64,
    pub sender_ms: u64,
}

/// The latest fix of one source and when it first arrived here.
#[derive(Debug, Clone)]
pub struct Track<T> {
    latest: Option<Arrived<T>>,
}

#[derive(Debug, Clone, Copy)]
pub struct Arrived<T> {
    pub fix: T,
    /// Flight seconds since start (this runtime's clock) of the first
    /// message carrying this fix.
    pub t: f64,
    /// The same arrival on the wall clock, for latency.
    pub wall: Instant,
    sender_ms: u64,
}

impl<T> Default for Track<T> {
    fn default() -> Self {
        Track { latest: None }
    }
}

impl<T: Copy> Track<T> {
    /// Records a fix; false when it repeats the previous one's sender
    /// timestamp (the same fix again: its age keeps growing). A sender
    /// timestamp of 0 means no clock, so every message is a new fix; one
    /// that goes backwards is a sender reboot, also a new fix.
    pub fn update(&mut self, fix: T, sender_ms: u64, t: f64, wall: Instant) -> bool {
        if let Some(prev) = &self.latest {
            if sender_ms != 0 && prev.sender_ms == sender_ms {
                return false;
            }
        }
        self.latest = Some(Arrived {
            fix,
            t,
            wall,
            sender_ms,
        });
        true
    }

    pub fn latest(&self) -> Option<&Arrived<T>> {
        self.latest.as_ref()
    }

    /// The sender's timestamp (ms) of the latest fix, so a log names the
    /// exact fix a decision used; `None` before the first.
    pub fn sender_ms(&self) -> Option<u64> {
        self.latest.as_ref().map(|a| a.sender_ms)
    }

    /// Seconds since the latest fix arrived; `None` before the first.
    pub fn age(&self, t: f64) -> Option<f64> {
        self.latest.as_ref().map(|a| (t - a.t).max(0.0))
    }
}

/// Compass angle (clockwise from north) -> counter-clockwise from east.
pub fn compass_to_math(rad_cw_from_north: f64) -> f64 {
    tandem::wrap_angle(std::f64::consts::FRAC_PI_2 - rad_cw_from_north)
}

/// An aircraft's course: the ground velocity's direction when it moves
/// (the models' kinematics are ground tracks), else the reported heading,
/// else the attitude's yaw.
pub fn uav_course(p: &PositionFix, yaw: Option<f64>) -> Option<f64> {
    if p.vn.hypot(p.ve) >= MIN_COURSE_SPEED {
        return Some(p.vn.atan2(p.ve));
    }
    p.heading_deg
        .map(|h| compass_to_math(h.to_radians()))
        .or(yaw.map(compass_to_math))
}

/// Where a roll state came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RollSource {
    /// The measured roll, nearest roll-set value.
    Attitude,
    /// The last commanded setpoint (the model's own meaning of `r`).
    Command,
    /// Nothing known yet: wings level.
    Level,
}

impl RollSource {
    pub fn name(self) -> &'static str {
        match self {
            RollSource::Attitude => "attitude",
            RollSource::Command => "command",
            RollSource::Level => "level",
        }
    }
}

/// The roll state `r` of an aircraft: the roll-set value nearest its
/// measured roll. A roll farther than `tol_deg` from every value (beyond
/// the set's ends, or a transient) is no evidence of which setpoint it
/// flies: then the last commanded setpoint stands, as in the model (`r` is
/// the previous setpoint), with a warning.
pub fn roll_state(
    rolls: &RollSet,
    measured_deg: Option<f64>,
    last_cmd: Option<RollIndex>,
    tol_deg: f64,
) -> (RollIndex, RollSource, Option<String>) {
    let fallback = || match last_cmd {
        Some(r) => (r, RollSource::Command),
        None => (rolls.zero(), RollSource::Level),
    };
    let Some(m) = measured_deg.filter(|m| m.is_finite()) else {
        let (r, s) = fallback();
        return (r, s, None);
    };
    let (best, dist) = rolls
        .degrees()
        .iter()
        .enumerate()
        .map(|(i, d)| (i as RollIndex, (d - m).abs()))
        .fold(
            (rolls.zero(), f64::INFINITY),
            |a, b| if b.1 < a.1 { b } else { a },
        );
    if dist <= tol_deg {
        return (best, RollSource::Attitude, None);
    }
    let (r, s) = fallback();
    let w = format!(
        "measured roll {m:.1} deg is {dist:.1} deg from the nearest roll-set value {} (tolerance {tol_deg}): using the {} roll {}",
        rolls.deg(best),
        s.name(),
        rolls.deg(r)
    );
    (r, s, Some(w))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn equirectangular_is_metric_near_the_origin() {
        let o = Origin::new(47.0, 8.0);
        let (e, n) = o.local(47.0 + 1e-3, 8.0 + 1e-3);
        // 1e-3 deg of latitude is 111.2 m; of longitude, times cos(47 deg).
        assert!((n - 111.195).abs() < 0.01, "{n}");
        assert!((e - 111.195 * 47f64.to_radians().cos()).abs() < 0.01, "{e}");
        let (e, _) = Origin::new(0.0, 179.9999).local(0.0, -179.9999);
        assert!((e - 22.24).abs() < 0.01, "antimeridian: {e}");
    }

    #[test]
    fn course_from_velocity_then_heading_then_yaw() {
        let mut p = PositionFix {
            lat_deg: 0.0,
            lon_deg: 0.0,
            alt_msl: 0.0,
            vn: 10.0,
            ve: 0.0,
            heading_deg: Some(90.0),
            sender_ms: 1,
        };
        // North is +90 deg counter-clockwise from east.
        assert!((uav_course(&p, None).unwrap() - std::f64::consts::FRAC_PI_2).abs() < 1e-12);
        p.vn = 0.0;
        // Compass 90 (east) is 0.
        assert!(uav_course(&p, None).unwrap().abs() < 1e-12);
        p.heading_deg = None;
        let west = uav_course(&p, Some(270f64.to_radians())).unwrap();
        assert!((west.abs() - std::f64::consts::PI).abs() < 1e-9);
        assert_eq!(uav_course(&p, None), None);
    }

    #[test]
    fn repeated_sender_timestamps_do_not_refresh_a_fix() {
        let now = Instant::now();
        let mut t: Track<u32> = Track::default();
        assert!(t.update(1, 500, 0.0, now));
        assert!(!t.update(1, 500, 3.0, now), "same fix again");
        assert_eq!(t.age(3.0), Some(3.0));
        // A jump far ahead or back (skew, reboot) is a new fix: only our
        // arrival clock dates it.
        assert!(t.update(2, 4_000_000_000, 3.5, now));
        assert_eq!(t.age(3.5), Some(0.0));
        assert!(t.update(3, 10, 4.0, now));
        // No sender clock at all: every message is new.
        assert!(t.update(4, 0, 5.0, now));
        assert!(t.update(4, 0, 6.0, now));
        assert_eq!(t.age(6.5), Some(0.5));
    }

    #[test]
    fn roll_state_maps_to_the_nearest_value_within_tolerance() {
        let rolls = RollSet::new(&[-30.0, -15.0, 0.0, 15.0, 30.0]);
        assert_eq!(roll_state(&rolls, Some(13.2), None, 5.0).0, 3);
        assert_eq!(roll_state(&rolls, Some(-31.0), None, 5.0).0, 0);
        let (r, s, w) = roll_state(&rolls, Some(41.0), Some(4), 5.0);
        assert_eq!((r, s), (4, RollSource::Command));
        assert!(w.unwrap().contains("41.0 deg"));
        let (r, s, w) = roll_state(&rolls, Some(7.5), None, 5.0);
        assert_eq!((r, s), (2, RollSource::Level));
        assert!(w.is_some());
        assert_eq!(
            roll_state(&rolls, Some(f64::NAN), Some(1), 5.0).1,
            RollSource::Command
        );
    }
}
