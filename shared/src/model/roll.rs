//! The roll set `C`, allowed setpoints `U(r)`, and the roll library
//! `Phi(r, u)` (SPEC 2.1): synthesis from the reduced roll-loop model, CSV
//! import with full validation, CSV export, and a content hash.

use crate::model::config::{Config, DEFAULT_PRESET, LIBRARY_CONTENT_PREFIX};
use crate::num::rng::{Purpose, StreamKey};
use sha2::{Digest, Sha256};
use std::collections::BTreeMap;
use std::fmt::Write as _;

/// Index of a roll level in `C` (0 = most negative).
pub type RollIndex = u8;

/// The discrete roll set `C`, uniformly spaced by `Delta` and symmetric about 0.
#[derive(Debug, Clone, PartialEq)]
pub struct RollSet {
    deg: Vec<f64>,
    rad: Vec<f64>,
}

impl RollSet {
    /// From a validated config.
    pub fn from_config(cfg: &Config) -> Self {
        Self::new(&cfg.uav.roll_set_deg)
    }

    /// From degrees; callers pass a set that passed `Config::validate`.
    pub fn new(deg: &[f64]) -> Self {
        RollSet {
            deg: deg.to_vec(),
            rad: deg.iter().map(|d| d.to_radians()).collect(),
        }
    }

    pub fn len(&self) -> usize {
        self.deg.len()
    }

    pub fn is_empty(&self) -> bool {
        self.deg.is_empty()
    }

    pub fn deg(&self, r: RollIndex) -> f64 {
        self.deg[r as usize]
    }

    pub fn rad(&self, r: RollIndex) -> f64 {
        self.rad[r as usize]
    }

    pub fn degrees(&self) -> &[f64] {
        &self.deg
    }

    /// The index of the level closest to `deg` when within 1e-6 deg.
    pub fn index_of_deg(&self, deg: f64) -> Option<RollIndex> {
        self.deg
            .iter()
            .position(|c| (c - deg).abs() < 1e-6)
            .map(|i| i as RollIndex)
    }

    /// The index of the level 0 deg.
    pub fn zero(&self) -> RollIndex {
        (self.len() / 2) as RollIndex
    }

    /// Reflection `r -> -r` (the set is symmetric).
    #[inline]
    pub fn mirror(&self, r: RollIndex) -> RollIndex {
        (self.len() - 1 - r as usize) as RollIndex
    }

    /// `U(r) = {r - Delta, r, r + Delta} ∩ C`, in increasing order.
    pub fn allowed(&self, r: RollIndex) -> impl Iterator<Item = RollIndex> + '_ {
        let lo = r.saturating_sub(1);
        let hi = (r as usize + 1).min(self.len() - 1) as RollIndex;
        lo..=hi
    }

    /// Whether `u ∈ U(r)`.
    #[inline]
    pub fn is_allowed(&self, r: RollIndex, u: RollIndex) -> bool {
        (u as usize) < self.len() && (u as i32 - r as i32).abs() <= 1
    }

    /// Dense index of the (r, u) pair: `3 r + (u - r + 1)`; some slots
    /// (off the ends of C) are never used.
    #[inline(always)]
    pub fn pair_slot(r: RollIndex, u: RollIndex) -> usize {
        3 * r as usize + (u as usize + 1 - r as usize)
    }

    /// Every (r, u) with `u ∈ U(r)`, in (r, u) order.
    pub fn pairs(&self) -> Vec<(RollIndex, RollIndex)> {
        (0..self.len() as RollIndex)
            .flat_map(|r| self.allowed(r).map(move |u| (r, u)))
            .collect()
    }
}

/// One sampled roll response over a hold period, on a uniform grid.
#[derive(Debug, Clone, PartialEq)]
pub struct RollTrajectory {
    /// Grid step, s; sample `i` is at `i * dt`, the last at `Ts`.
    pub dt: f64,
    /// Roll angle samples in degrees (positive = right wing down): the
    /// library's exchange unit, kept as is so CSV round trips are exact.
    pub phi_deg: Vec<f64>,
}

impl RollTrajectory {
    /// Samples in radians.
    pub fn phi_rad(&self) -> Vec<f64> {
        self.phi_deg.iter().map(|d| d.to_radians()).collect()
    }

    /// Roll (rad) at time `t` by linear interpolation (the library's model
    /// of `phi(t)` between samples).
    pub fn at(&self, t: f64) -> f64 {
        let n = self.phi_deg.len();
        let f = (t / self.dt).clamp(0.0, (n - 1) as f64);
        let i = (f.floor() as usize).min(n - 2);
        let w = f - i as f64;
        (self.phi_deg[i] * (1.0 - w) + self.phi_deg[i + 1] * w).to_radians()
    }
}

/// The roll library: `Phi(r, u)` for every `u ∈ U(r)`.
#[derive(Debug, Clone, PartialEq)]
pub struct RollLibrary {
    pub rolls: RollSet,
    /// Hold period the trajectories cover, s.
    pub ts: f64,
    /// Indexed by [`RollSet::pair_slot`]; unused slots are empty.
    slots: Vec<Vec<RollTrajectory>>,
    /// The file's metadata header (`# tandem-roll-library: key=value ...`),
    /// sorted by key; empty for the synthetic library and a file without one.
    meta: BTreeMap<String, String>,
}

/// A roll-library problem; CSV errors carry the 1-based line number.
#[derive(Debug, thiserror::Error)]
pub enum RollLibraryError {
    #[error("roll library {origin}, line {line}: {msg}")]
    Line {
        origin: String,
        line: usize,
        msg: String,
    },
    #[error("roll library {origin}: {msg}")]
    Library { origin: String, msg: String },
    #[error("roll library {origin}: {source}")]
    Io {
        origin: String,
        #[source]
        source: std::io::Error,
    },
}

/// Tolerance on "first sample at r", deg: flight logs rarely start exactly
/// on the setpoint, but a trajectory must start at its roll state.
pub const START_TOL_DEG: f64 = 0.01;
/// Relative tolerance on the uniformity of a time grid.
const GRID_TOL: f64 = 1e-6;

/// A metadata line of a library file: a comment above the column header,
/// `# tandem-roll-library: key=value key=value ...` (values without spaces).
/// Other `#` lines above the column header are free comments, not kept.
pub const META_PREFIX: &str = "# tandem-roll-library:";
/// The metadata key of the airspeed a library was recorded at, m/s.
pub const META_AIRSPEED: &str = "airspeed_mps";
/// Largest difference between a library's recorded airspeed and
/// `uav.airspeed_mean` accepted, m/s: a recorder trims to the requested
/// speed and writes it with a few decimals, so any real difference (another
/// speed, hence another turn rate `g tan(phi) / V` and another distance per
/// period) is far above it, while 0.05 m/s (0.25% at 20 m/s) is well under
/// the model's own per-period airspeed spread (`airspeed_std`, 0.8 m/s in
/// the presets).
pub const AIRSPEED_TOL_MPS: f64 = 0.05;

/// Largest roll library file read, bytes (64 MiB): the paper's library is
/// about 2 MB as CSV, so this leaves room for 30x more trajectories or a
/// finer grid while a wrong path (a disk image, `/dev/zero`) fails at once.
pub const MAX_CSV_BYTES: u64 = 64 << 20;

/// Reads a UTF-8 text file of at most `limit` bytes: a regular file's size is
/// checked before reading, anything else (a pipe, a device) is read only to
/// `limit + 1` bytes.
fn read_bounded(path: &str, limit: u64) -> Result<String, RollLibraryError> {
    use crate::num::bounded::{self, BoundedError};
    let bytes = bounded::read(std::path::Path::new(path), limit).map_err(|e| match e {
        BoundedError::Io(source) => RollLibraryError::Io {
            origin: path.to_string(),
            source,
        },
        too_big @ BoundedError::TooLarge { .. } => RollLibraryError::Library {
            origin: path.to_string(),
            msg: format!("{too_big} for a roll library"),
        },
        e @ BoundedError::NoWriter => RollLibraryError::Library {
            origin: path.to_string(),
            msg: e.to_string(),
        },
    })?;
    utf8(bytes, path)
}

/// Stored CSV bytes as text: strict UTF-8, the error naming `origin`.
fn utf8(bytes: Vec<u8>, origin: &str) -> Result<String, RollLibraryError> {
    String::from_utf8(bytes).map_err(|e| RollLibraryError::Library {
        origin: origin.to_string(),
        msg: format!(
            "is not UTF-8 text (invalid byte at offset {})",
            e.utf8_error().valid_up_to()
        ),
    })
}

/// Parses the `traj` column: a non-negative integer, with what is wrong otherwise.
fn parse_traj(s: &str) -> Result<u64, String> {
    if let Ok(id) = s.parse::<u64>() {
        return Ok(id);
    }
    let digits = |t: &str| !t.is_empty() && t.bytes().all(|b| b.is_ascii_digit());
    Err(if s.strip_prefix('-').is_some_and(digits) {
        format!("traj `{s}` is negative; trajectory ids are non-negative integers")
    } else if digits(s) {
        format!(
            "traj `{s}` is too large for a trajectory id (at most {})",
            u64::MAX
        )
    } else {
        format!("traj `{s}` is not an integer (a trajectory id like 0, 1, 2)")
    })
}

impl RollLibrary {
    pub fn trajectories(&self, r: RollIndex, u: RollIndex) -> &[RollTrajectory] {
        &self.slots[RollSet::pair_slot(r, u)]
    }

    /// Synthesises the default library (SPEC 2.1) from the config's reduced
    /// roll-loop model, seeded by the job seed.
    ///
    /// The library is made mirror-symmetric, as the model is: trajectories
    /// are drawn for one pair of each mirror pair `(r, u), (-r, -u)` (one
    /// stream per drawn pair) and negated for the other; the self-mirror
    /// pair `(0, 0)` gets `ceil(N/2)` draws plus the negation of the first
    /// `floor(N/2)`. With the same draws a mirrored state then takes the
    /// mirrored path, so reflection (SPEC 6) is an exact symmetry of the
    /// default model, not only a statistical one.
    pub fn synthesize(cfg: &Config) -> Result<Self, RollLibraryError> {
        let rolls = RollSet::from_config(cfg);
        let p = &cfg.roll_library;
        let n = p.trajectories;
        let mut slots = vec![Vec::new(); 3 * rolls.len()];
        for (r, u) in rolls.pairs() {
            let (mr, mu) = (rolls.mirror(r), rolls.mirror(u));
            if (mr, mu) < (r, u) {
                continue; // filled as the mirror of (mr, mu)
            }
            let key = StreamKey::new(cfg.seed, Purpose::RollLibrary, &[r as u64, u as u64]);
            let mut rng = key.stream(0);
            let own = if (mr, mu) == (r, u) { n.div_ceil(2) } else { n };
            let mut out = Vec::with_capacity(n);
            for _ in 0..own {
                out.push(draw_trajectory(cfg, &rolls, r, u, &mut rng)?);
            }
            let mirrored: Vec<RollTrajectory> = out
                .iter()
                .map(|t| {
                    let mut phi_deg: Vec<f64> = t.phi_deg.iter().map(|x| -x).collect();
                    phi_deg[0] = rolls.deg(mr);
                    RollTrajectory { dt: t.dt, phi_deg }
                })
                .collect();
            if (mr, mu) == (r, u) {
                out.extend(mirrored.into_iter().take(n - own));
            } else {
                slots[RollSet::pair_slot(mr, mu)] = mirrored;
            }
            slots[RollSet::pair_slot(r, u)] = out;
        }
        Ok(RollLibrary {
            rolls,
            ts: cfg.timing.ts,
            slots,
            meta: BTreeMap::new(),
        })
    }

    /// The library a job uses: the configured CSV file, or the synthetic one.
    pub fn for_config(cfg: &Config) -> Result<Self, RollLibraryError> {
        match &cfg.roll_library.file {
            Some(path) if path.starts_with(LIBRARY_CONTENT_PREFIX) => Err(RollLibraryError::Library {
                origin: path.clone(),
                msg: "roll_library.file names a library by content hash (a job's stored config); set it to the CSV file's path".into(),
            }),
            Some(path) => {
                check_synthesis_fields_unset(path, cfg)?;
                let text = read_bounded(path, MAX_CSV_BYTES)?;
                let lib = Self::from_csv(&text, path, cfg)?;
                lib.check_trajectory_counts(path, cfg)?;
                lib.check_airspeed(path, cfg)?;
                Ok(lib)
            }
            None => Self::synthesize(cfg),
        }
    }

    /// A user's file against its config: every `(r, u)` pair with the same
    /// number of trajectories, and that number `roll_library.trajectories`,
    /// so the config describes the library it trains on (with `file` set,
    /// the synthesis fields are not used, and a silently ignored
    /// `trajectories` misled). Checked where a user's config names a file,
    /// not in [`from_csv`](Self::from_csv): stored libraries of existing
    /// jobs decode as they always did.
    fn check_trajectory_counts(&self, origin: &str, cfg: &Config) -> Result<(), RollLibraryError> {
        let err = |msg: String| RollLibraryError::Library {
            origin: origin.to_string(),
            msg,
        };
        let pair =
            |(r, u): (RollIndex, RollIndex)| format!("({} -> {} deg)", self.rolls.deg(r), self.rolls.deg(u));
        let counts: Vec<((RollIndex, RollIndex), usize)> = self
            .rolls
            .pairs()
            .into_iter()
            .map(|p| (p, self.trajectories(p.0, p.1).len()))
            .collect();
        let (Some(lo), Some(hi)) = (
            counts.iter().min_by_key(|c| c.1),
            counts.iter().max_by_key(|c| c.1),
        ) else {
            return Ok(());
        };
        if lo.1 != hi.1 {
            return Err(err(format!(
                "trajectory counts differ between (r, u) pairs: {} has {}, {} has {}; every pair needs the same number (roll_library.trajectories)",
                pair(lo.0),
                lo.1,
                pair(hi.0),
                hi.1
            )));
        }
        let want = cfg.roll_library.trajectories;
        if hi.1 != want {
            return Err(err(format!(
                "has {} trajectories per (r, u) pair, but roll_library.trajectories = {want}: with `file` set the library comes from the file, so set trajectories = {}",
                hi.1, hi.1
            )));
        }
        Ok(())
    }

    /// The metadata header's `key = value` pairs, sorted by key (empty
    /// without a header).
    pub fn metadata(&self) -> &BTreeMap<String, String> {
        &self.meta
    }

    /// The airspeed the library was recorded at (`airspeed_mps` in its
    /// header), m/s; `from_csv` checked it is a positive finite number.
    pub fn recorded_airspeed(&self) -> Option<f64> {
        self.meta.get(META_AIRSPEED).and_then(|v| v.parse().ok())
    }

    /// A header's `airspeed_mps` must be the config's `uav.airspeed_mean`
    /// (within [`AIRSPEED_TOL_MPS`]): the responses are the aircraft's at
    /// that speed. A file without the key is not checked.
    fn check_airspeed(&self, origin: &str, cfg: &Config) -> Result<(), RollLibraryError> {
        let Some(v) = self.recorded_airspeed() else {
            return Ok(());
        };
        let want = cfg.uav.airspeed_mean;
        if (v - want).abs() > AIRSPEED_TOL_MPS {
            return Err(RollLibraryError::Library {
                origin: origin.to_string(),
                msg: format!(
                    "was recorded at {META_AIRSPEED} = {v} m/s (its header), but uav.airspeed_mean = {want} m/s; \
                     they must agree within {AIRSPEED_TOL_MPS} m/s (roll responses and turn rates depend on airspeed): \
                     record the library at {want} m/s or set uav.airspeed_mean = {v}"
                ),
            });
        }
        Ok(())
    }

    /// CSV `r_deg,u_deg,traj,t_s,phi_deg`, one row per sample, below the
    /// metadata header when the library has one (so a job's stored copy
    /// keeps it, and its content hash).
    pub fn to_csv(&self) -> String {
        let mut s = String::new();
        if !self.meta.is_empty() {
            s.push_str(META_PREFIX);
            for (k, v) in &self.meta {
                let _ = write!(s, " {k}={v}");
            }
            s.push('\n');
        }
        s.push_str("r_deg,u_deg,traj,t_s,phi_deg\n");
        for (r, u) in self.rolls.pairs() {
            for (j, tr) in self.trajectories(r, u).iter().enumerate() {
                for (i, phi) in tr.phi_deg.iter().enumerate() {
                    // `{}` prints the shortest string that round-trips.
                    let _ = writeln!(
                        s,
                        "{},{},{},{},{}",
                        self.rolls.deg(r),
                        self.rolls.deg(u),
                        j,
                        i as f64 * tr.dt,
                        phi
                    );
                }
            }
        }
        s
    }

    /// Parses and validates a CSV library against the config's roll set and
    /// `Ts`: every `(r, u)` with `u ∈ U(r)` present, uniform time grids
    /// covering `[0, Ts]`, finite values, first sample at `r`.
    /// A library as stored bytes (a job's roll-library blob): strict UTF-8,
    /// then [`from_csv`](Self::from_csv). The one way every reader of a
    /// stored library decodes it.
    pub fn from_csv_bytes(bytes: Vec<u8>, origin: &str, cfg: &Config) -> Result<Self, RollLibraryError> {
        Self::from_csv(&utf8(bytes, origin)?, origin, cfg)
    }

    pub fn from_csv(text: &str, origin: &str, cfg: &Config) -> Result<Self, RollLibraryError> {
        let rolls = RollSet::from_config(cfg);
        let ts = cfg.timing.ts;
        let line_err = |line: usize, msg: String| RollLibraryError::Line {
            origin: origin.to_string(),
            line,
            msg,
        };
        let lib_err = |msg: String| RollLibraryError::Library {
            origin: origin.to_string(),
            msg,
        };
        let mut lines = text.lines().enumerate();
        // key -> (value, line): the metadata header, above the column header.
        let mut meta: BTreeMap<String, (String, usize)> = BTreeMap::new();
        let header = loop {
            match lines.next() {
                Some((_, l)) if l.trim().is_empty() => continue,
                Some((i, l)) if l.trim_start().starts_with('#') => {
                    if let Some(rest) = l.trim_start().strip_prefix(META_PREFIX) {
                        parse_meta(rest, i + 1, &mut meta).map_err(|m| line_err(i + 1, m))?;
                    }
                    continue;
                }
                Some((i, l)) => break (i + 1, l),
                None => {
                    return Err(lib_err(
                        "is empty (expected header r_deg,u_deg,traj,t_s,phi_deg)".into(),
                    ))
                }
            }
        };
        let cols: Vec<&str> = header.1.split(',').map(|c| c.trim()).collect();
        if cols != ["r_deg", "u_deg", "traj", "t_s", "phi_deg"] {
            return Err(line_err(
                header.0,
                format!(
                    "header must be `r_deg,u_deg,traj,t_s,phi_deg`, got `{}`",
                    header.1.trim()
                ),
            ));
        }
        // (slot, traj id) -> (first line, samples (t, phi_deg)).
        type Samples = Vec<(f64, f64, usize)>;
        let mut trajs: BTreeMap<(usize, u64), Samples> = BTreeMap::new();
        for (i, l) in lines {
            let line = i + 1;
            if l.trim().is_empty() {
                continue;
            }
            let f: Vec<&str> = l.split(',').map(|c| c.trim()).collect();
            if f.len() != 5 {
                return Err(line_err(line, format!("expected 5 fields, got {}", f.len())));
            }
            let num = |k: usize, name: &str| -> Result<f64, RollLibraryError> {
                let x: f64 = f[k]
                    .parse()
                    .map_err(|_| line_err(line, format!("{name} `{}` is not a number", f[k])))?;
                if !x.is_finite() {
                    return Err(line_err(line, format!("{name} `{}` is not finite", f[k])));
                }
                Ok(x)
            };
            let r_deg = num(0, "r_deg")?;
            let u_deg = num(1, "u_deg")?;
            let traj = parse_traj(f[2]).map_err(|m| line_err(line, m))?;
            let t = num(3, "t_s")?;
            let phi = num(4, "phi_deg")?;
            let r = rolls.index_of_deg(r_deg).ok_or_else(|| {
                line_err(
                    line,
                    format!("r_deg {r_deg} is not in the roll set {:?}", rolls.degrees()),
                )
            })?;
            let u = rolls.index_of_deg(u_deg).ok_or_else(|| {
                line_err(
                    line,
                    format!("u_deg {u_deg} is not in the roll set {:?}", rolls.degrees()),
                )
            })?;
            if !rolls.is_allowed(r, u) {
                return Err(line_err(
                    line,
                    format!("setpoint u_deg {u_deg} is not allowed from r_deg {r_deg} (|u - r| > Delta)"),
                ));
            }
            if phi.abs() >= 90.0 {
                return Err(line_err(line, format!("phi_deg {phi} must be within (-90, 90)")));
            }
            trajs
                .entry((RollSet::pair_slot(r, u), traj))
                .or_default()
                .push((t, phi, line));
        }
        // A one-sample trajectory or a repeated time is almost always a
        // mistyped id: report it on its own line(s) before the grid checks
        // blame the trajectory the line was taken from.
        for samples in trajs.values_mut() {
            samples.sort_by(|a, b| a.0.total_cmp(&b.0));
        }
        for ((slot, id), samples) in &trajs {
            let (r, u) = slot_pair(*slot);
            for w in samples.windows(2) {
                if w[0].0 == w[1].0 {
                    return Err(line_err(
                        w[1].2,
                        format!(
                            "trajectory {id} of ({} -> {} deg): duplicate time t_s = {} (also on line {}; a mistyped traj id?)",
                            rolls.deg(r),
                            rolls.deg(u),
                            w[1].0,
                            w[0].2
                        ),
                    ));
                }
            }
            if let [(_, _, line)] = samples[..] {
                let others = trajs.range((*slot, 0)..=(*slot, u64::MAX)).count() - 1;
                return Err(line_err(
                    line,
                    format!(
                        "traj {id}: this is the only sample of trajectory {id} of ({} -> {} deg), which needs at least 2 (the pair has {others} other trajectories; a mistyped id?)",
                        rolls.deg(r),
                        rolls.deg(u)
                    ),
                ));
            }
        }
        let mut slots = vec![Vec::new(); 3 * rolls.len()];
        for ((slot, id), samples) in trajs {
            let (r, u) = slot_pair(slot);
            let what = format!("trajectory {id} of ({} -> {} deg)", rolls.deg(r), rolls.deg(u));
            if samples.len() < 2 {
                return Err(lib_err(format!(
                    "{what} has {} sample(s); need at least 2",
                    samples.len()
                )));
            }
            let (t0, phi0, line0) = samples[0];
            if t0.abs() > GRID_TOL * ts {
                return Err(line_err(
                    line0,
                    format!("{what} must start at t_s = 0, starts at {t0}"),
                ));
            }
            let t_end = samples[samples.len() - 1].0;
            if (t_end - ts).abs() > GRID_TOL * ts {
                return Err(lib_err(format!(
                    "{what} must end at t_s = Ts = {ts} (timing.ts), ends at {t_end}"
                )));
            }
            let dt = ts / (samples.len() - 1) as f64;
            for (k, s) in samples.iter().enumerate() {
                if (s.0 - k as f64 * dt).abs() > GRID_TOL * ts {
                    return Err(line_err(
                        s.2,
                        format!(
                            "{what}: time grid is not uniform (t_s = {}, expected {})",
                            s.0,
                            k as f64 * dt
                        ),
                    ));
                }
            }
            if (phi0 - rolls.deg(r)).abs() > START_TOL_DEG {
                return Err(line_err(
                    line0,
                    format!(
                        "{what} must start at its roll state r = {} deg (within {START_TOL_DEG} deg), starts at {phi0}",
                        rolls.deg(r)
                    ),
                ));
            }
            slots[slot].push(RollTrajectory {
                dt,
                phi_deg: samples.iter().map(|s| s.1).collect(),
            });
        }
        for (r, u) in rolls.pairs() {
            if slots[RollSet::pair_slot(r, u)].is_empty() {
                return Err(lib_err(format!(
                    "no trajectory for (r, u) = ({} deg, {} deg); every u in U(r) must be present",
                    rolls.deg(r),
                    rolls.deg(u)
                )));
            }
        }
        Ok(RollLibrary {
            rolls,
            ts,
            slots,
            meta: meta.into_iter().map(|(k, (v, _))| (k, v)).collect(),
        })
    }

    /// SHA-256 of the library's content (roll set, Ts, every sample's bits,
    /// and the metadata header's pairs when there is one), independent of
    /// how it was produced or formatted (key order, spacing, free comments).
    /// The header is part of the content: it says what the library is (an
    /// aircraft at an airspeed), and a config is checked against it, so one
    /// set of samples under two headers is two inputs. Without a header
    /// nothing is added, so the hash of such a file is what it always was.
    pub fn content_hash(&self) -> String {
        let mut h = Sha256::new();
        h.update(b"tandem-roll-library-v1\0");
        h.update(self.ts.to_le_bytes());
        h.update((self.rolls.len() as u64).to_le_bytes());
        for d in self.rolls.degrees() {
            h.update(d.to_le_bytes());
        }
        for (r, u) in self.rolls.pairs() {
            let trs = self.trajectories(r, u);
            h.update([r, u]);
            h.update((trs.len() as u64).to_le_bytes());
            for tr in trs {
                h.update(tr.dt.to_le_bytes());
                h.update((tr.phi_deg.len() as u64).to_le_bytes());
                for p in &tr.phi_deg {
                    h.update(p.to_le_bytes());
                }
            }
        }
        if !self.meta.is_empty() {
            h.update(b"meta\0");
            h.update((self.meta.len() as u64).to_le_bytes());
            for (k, v) in &self.meta {
                for b in [k, v] {
                    h.update((b.len() as u64).to_le_bytes());
                    h.update(b.as_bytes());
                }
            }
        }
        hex::encode(h.finalize())
    }
}

/// The `key=value` pairs of one metadata line (after [`META_PREFIX`]) into
/// `meta`; the message says what is wrong with a pair.
fn parse_meta(rest: &str, line: usize, meta: &mut BTreeMap<String, (String, usize)>) -> Result<(), String> {
    for tok in rest.split_whitespace() {
        let Some((k, v)) = tok.split_once('=') else {
            return Err(format!(
                "metadata `{tok}` is not key=value (the header is `{META_PREFIX} key=value key=value ...`, values without spaces)"
            ));
        };
        let key_ok = !k.is_empty()
            && k.bytes()
                .all(|b| b.is_ascii_alphanumeric() || b == b'_' || b == b'-' || b == b'.');
        if !key_ok {
            return Err(format!(
                "metadata key `{k}` must be letters, digits, `_`, `-` or `.`"
            ));
        }
        if v.is_empty() {
            return Err(format!("metadata `{k}` has an empty value"));
        }
        if k == META_AIRSPEED && !v.parse::<f64>().is_ok_and(|x| x.is_finite() && x > 0.0) {
            return Err(format!(
                "metadata {META_AIRSPEED} = `{v}` is not a positive number of m/s"
            ));
        }
        if let Some((_, first)) = meta.get(k) {
            return Err(format!("metadata key `{k}` is repeated (first on line {first})"));
        }
        meta.insert(k.to_string(), (v.to_string(), line));
    }
    Ok(())
}

/// With `file` set the library is the file's, so a synthesis field set to
/// anything but its default (the presets' value, the same in every preset)
/// would be ignored without a word: refused, naming the fields.
fn check_synthesis_fields_unset(origin: &str, cfg: &Config) -> Result<(), RollLibraryError> {
    let err = |msg: String| RollLibraryError::Library {
        origin: origin.to_string(),
        msg,
    };
    let d = Config::preset(DEFAULT_PRESET)
        .map_err(|e| err(format!("the default preset does not load: {e}")))?
        .roll_library;
    let p = &cfg.roll_library;
    let fmt2 = |x: [f64; 2]| format!("[{}, {}]", x[0], x[1]);
    let fields = [
        ("wn", fmt2(p.wn), fmt2(d.wn), p.wn == d.wn),
        ("zeta", fmt2(p.zeta), fmt2(d.zeta), p.zeta == d.zeta),
        (
            "gust_tau",
            p.gust_tau.to_string(),
            d.gust_tau.to_string(),
            p.gust_tau == d.gust_tau,
        ),
        (
            "gust_std_deg",
            p.gust_std_deg.to_string(),
            d.gust_std_deg.to_string(),
            p.gust_std_deg == d.gust_std_deg,
        ),
        (
            "integration_dt",
            p.integration_dt.to_string(),
            d.integration_dt.to_string(),
            p.integration_dt == d.integration_dt,
        ),
        (
            "grid_dt",
            p.grid_dt.to_string(),
            d.grid_dt.to_string(),
            p.grid_dt == d.grid_dt,
        ),
        (
            "settle_tol_deg",
            p.settle_tol_deg.to_string(),
            d.settle_tol_deg.to_string(),
            p.settle_tol_deg == d.settle_tol_deg,
        ),
    ];
    let set: Vec<String> = fields
        .iter()
        .filter(|f| !f.3)
        .map(|(name, got, default, _)| format!("roll_library.{name} = {got} (default {default})"))
        .collect();
    if set.is_empty() {
        return Ok(());
    }
    Err(err(format!(
        "roll_library.file is set, so the library comes from the file and the synthesis fields are not used, but {} {} set: \
         remove {} or set {} to the default, or remove `file` to synthesise",
        set.join(", "),
        if set.len() == 1 { "is" } else { "are" },
        if set.len() == 1 { "it" } else { "them" },
        if set.len() == 1 { "it" } else { "them" },
    )))
}

/// One settled trajectory from `r` toward `u` (redrawn while it does not settle).
fn draw_trajectory(
    cfg: &Config,
    rolls: &RollSet,
    r: RollIndex,
    u: RollIndex,
    rng: &mut crate::num::rng::Stream,
) -> Result<RollTrajectory, RollLibraryError> {
    let p = &cfg.roll_library;
    let substeps = (p.grid_dt / p.integration_dt).round() as usize;
    let n_grid = (cfg.timing.ts / p.grid_dt).round() as usize;
    let h = p.grid_dt / substeps as f64;
    let gust_sd = p.gust_std_deg.to_radians();
    let decay = crate::num::trig::exp(-h / p.gust_tau);
    let innov = gust_sd * (1.0 - decay * decay).sqrt();
    let tol = p.settle_tol_deg.to_radians();
    let (r0, u0) = (rolls.rad(r), rolls.rad(u));
    for _ in 0..1000 {
        let wn = rng.uniform_in(p.wn[0], p.wn[1]);
        let zeta = rng.uniform_in(p.zeta[0], p.zeta[1]);
        // Gust starts from its stationary law; held over each fine step and
        // advanced by the exact OU transition.
        let mut gust = gust_sd * rng.normal();
        let (mut phi, mut rate) = (r0, 0.0f64);
        let mut samples = Vec::with_capacity(n_grid + 1);
        samples.push(phi);
        for _ in 0..n_grid {
            for _ in 0..substeps {
                (phi, rate) = rk4_roll(phi, rate, u0, wn, zeta, gust, h);
                gust = gust * decay + innov * rng.normal();
            }
            samples.push(phi);
        }
        if (phi - u0).abs() <= tol && samples.iter().all(|x| x.abs() < 1.5) {
            let mut phi_deg: Vec<f64> = samples.iter().map(|x| x.to_degrees()).collect();
            // The start is the roll state exactly (no conversion noise).
            phi_deg[0] = rolls.deg(r);
            return Ok(RollTrajectory {
                dt: p.grid_dt,
                phi_deg,
            });
        }
    }
    Err(RollLibraryError::Library {
        origin: "<synthetic>".into(),
        msg: format!(
            "1000 draws in a row for ({} -> {} deg) failed to settle within roll_library.settle_tol_deg = {} deg: \
             the roll-loop parameters cannot meet it",
            rolls.deg(r),
            rolls.deg(u),
            p.settle_tol_deg
        ),
    })
}

fn slot_pair(slot: usize) -> (RollIndex, RollIndex) {
    let r = slot / 3;
    let u = r + slot % 3 - 1;
    (r as RollIndex, u as RollIndex)
}

/// One RK4 step of `phi'' = wn^2 (u - phi) - 2 zeta wn phi' + w`.
fn rk4_roll(phi: f64, rate: f64, u: f64, wn: f64, zeta: f64, w: f64, h: f64) -> (f64, f64) {
    let acc = |p: f64, q: f64| wn * wn * (u - p) - 2.0 * zeta * wn * q + w;
    let (k1p, k1q) = (rate, acc(phi, rate));
    let (k2p, k2q) = (
        rate + 0.5 * h * k1q,
        acc(phi + 0.5 * h * k1p, rate + 0.5 * h * k1q),
    );
    let (k3p, k3q) = (
        rate + 0.5 * h * k2q,
        acc(phi + 0.5 * h * k2p, rate + 0.5 * h * k2q),
    );
    let (k4p, k4q) = (rate + h * k3q, acc(phi + h * k3p, rate + h * k3q));
    (
        phi + h / 6.0 * (k1p + 2.0 * k2p + 2.0 * k3p + k4p),
        rate + h / 6.0 * (k1q + 2.0 * k2q + 2.0 * k3q + k4q),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    fn quick() -> Config {
        let mut c = Config::preset("quick").unwrap();
        c.roll_library.trajectories = 5;
        c
    }

    #[test]
    fn allowed_setpoints() {
        let rs = RollSet::new(&[-30.0, -15.0, 0.0, 15.0, 30.0]);
        assert_eq!(rs.allowed(0).collect::<Vec<_>>(), vec![0, 1]);
        assert_eq!(rs.allowed(2).collect::<Vec<_>>(), vec![1, 2, 3]);
        assert_eq!(rs.allowed(4).collect::<Vec<_>>(), vec![3, 4]);
        assert_eq!(rs.pairs().len(), 13);
        assert_eq!(rs.mirror(0), 4);
        assert_eq!(rs.zero(), 2);
        for (r, u) in rs.pairs() {
            assert_eq!(slot_pair(RollSet::pair_slot(r, u)), (r, u));
        }
    }

    #[test]
    fn synthetic_library_is_reproducible_and_settles() {
        let cfg = quick();
        let a = RollLibrary::synthesize(&cfg).unwrap();
        let b = RollLibrary::synthesize(&cfg).unwrap();
        assert_eq!(a.content_hash(), b.content_hash());
        let mut other = cfg.clone();
        other.seed += 1;
        assert_ne!(
            RollLibrary::synthesize(&other).unwrap().content_hash(),
            a.content_hash()
        );
        for (r, u) in a.rolls.pairs() {
            let trs = a.trajectories(r, u);
            assert_eq!(trs.len(), 5);
            for tr in trs {
                assert_eq!(tr.phi_deg.len(), 41);
                assert_eq!(tr.phi_deg[0], a.rolls.deg(r));
                assert!((tr.phi_deg[40] - a.rolls.deg(u)).abs() <= 3.0);
            }
        }
    }

    #[test]
    fn paper_library_hash_is_pinned() {
        // The default library is a job input whose hash is in every policy's
        // provenance; a change to synthesis must be deliberate (and noted).
        let lib = RollLibrary::synthesize(&Config::preset("paper").unwrap()).unwrap();
        assert_eq!(
            lib.content_hash(),
            "496d65c5c64065ca7f49aade0d20a888c468a90b7987cb8a97185614354ba3bb"
        );
    }

    #[test]
    fn synthetic_library_is_mirror_symmetric() {
        let lib = RollLibrary::synthesize(&quick()).unwrap();
        let rs = &lib.rolls;
        for (r, u) in rs.pairs() {
            let a = lib.trajectories(r, u);
            let b = lib.trajectories(rs.mirror(r), rs.mirror(u));
            assert_eq!(a.len(), b.len());
            if (rs.mirror(r), rs.mirror(u)) == (r, u) {
                // Self-mirror pair: the second half mirrors the first.
                let h = a.len().div_ceil(2);
                for j in 0..a.len() - h {
                    assert!(a[j]
                        .phi_deg
                        .iter()
                        .zip(&a[h + j].phi_deg)
                        .skip(1)
                        .all(|(x, y)| *x == -*y));
                }
            } else {
                for (x, y) in a.iter().zip(b) {
                    assert!(x.phi_deg.iter().zip(&y.phi_deg).all(|(p, q)| *p == -*q));
                }
            }
        }
    }

    #[test]
    fn csv_roundtrip_preserves_content_hash() {
        let cfg = quick();
        let a = RollLibrary::synthesize(&cfg).unwrap();
        let b = RollLibrary::from_csv(&a.to_csv(), "mem", &cfg).unwrap();
        assert_eq!(a.content_hash(), b.content_hash());
    }

    fn bad(csv: &str) -> String {
        RollLibrary::from_csv(csv, "bad.csv", &quick())
            .unwrap_err()
            .to_string()
    }

    /// A valid CSV with one edit applied to the rows matching `pred`.
    fn edited(edit: impl Fn(&mut Vec<String>)) -> String {
        let lib = RollLibrary::synthesize(&quick()).unwrap();
        let mut rows: Vec<String> = lib.to_csv().lines().map(String::from).collect();
        edit(&mut rows);
        rows.join("\n")
    }

    #[test]
    fn csv_validation_errors() {
        assert!(bad("").contains("empty"));
        assert!(bad("a,b,c\n").contains("header"));
        // Missing pair: drop every row of (30 -> 15).
        let e = bad(&edited(|rows| rows.retain(|l| !l.starts_with("30,15,"))));
        assert!(e.contains("(30 deg, 15 deg)"), "{e}");
        // Non-finite value.
        let e = bad(&edited(|rows| {
            rows[5] = rows[5].rsplit_once(',').map(|(a, _)| format!("{a},NaN")).unwrap()
        }));
        assert!(e.contains("line 6") && e.contains("not finite"), "{e}");
        // Not a number.
        let e = bad(&edited(|rows| rows[3] = rows[3].replacen("-30", "abc", 1)));
        assert!(e.contains("line 4") && e.contains("r_deg"), "{e}");
        // Roll not in the set.
        let e = bad(&edited(|rows| rows[3] = rows[3].replacen("-30", "-20", 1)));
        assert!(e.contains("not in the roll set"), "{e}");
        // Setpoint not allowed from r.
        let e = bad(&edited(|rows| rows.push("-30,0,0,0,-30".into())));
        assert!(e.contains("not allowed"), "{e}");
        // Wrong field count.
        let e = bad(&edited(|rows| rows[2].push_str(",1")));
        assert!(e.contains("line 3") && e.contains("5 fields"), "{e}");
        // First sample not at r.
        let e = bad(&edited(|rows| rows[1] = "-30,-30,0,0,-25".into()));
        assert!(e.contains("must start at its roll state"), "{e}");
        // Non-uniform grid: move one time stamp.
        let e = bad(&edited(|rows| {
            let f: Vec<&str> = rows[10].split(',').collect();
            rows[10] = format!(
                "{},{},{},{},{}",
                f[0],
                f[1],
                f[2],
                f[3].parse::<f64>().unwrap() + 0.01,
                f[4]
            );
        }));
        assert!(e.contains("not uniform"), "{e}");
        // Grid not covering [0, Ts]: drop the last sample of trajectory 0.
        let e = bad(&edited(|rows| {
            rows.remove(41);
        }));
        assert!(e.contains("must end at t_s = Ts"), "{e}");
        // Duplicate time.
        let e = bad(&edited(|rows| {
            let r = rows[2].clone();
            rows.insert(2, r)
        }));
        assert!(e.contains("duplicate"), "{e}");
        // |phi| >= 90.
        let e = bad(&edited(|rows| {
            rows[7] = rows[7].rsplit_once(',').map(|(a, _)| format!("{a},95")).unwrap()
        }));
        assert!(e.contains("(-90, 90)"), "{e}");
    }

    #[test]
    fn csv_bad_trajectory_id_is_reported_on_its_own_line() {
        // Row 10 is a sample of trajectory 0 of (-30 -> -30); a mistyped id
        // used to surface as "time grid is not uniform" on the next line.
        for (id, what) in [
            ("99999999999999999999", "too large"),
            ("-1", "negative"),
            ("1e9", "not an integer"),
            ("1.5", "not an integer"),
            ("1000000000", "only sample"),
            ("7", "only sample"),
            // An existing id: its trajectory gets a second sample at this time.
            ("3", "line 11"),
        ] {
            let e = bad(&edited(|rows| {
                let f: Vec<&str> = rows[10].split(',').collect();
                rows[10] = format!("{},{},{id},{},{}", f[0], f[1], f[3], f[4]);
            }));
            assert!(
                e.contains("line 11") && e.contains("traj") && e.contains(what),
                "{id}: {e}"
            );
        }
    }

    #[test]
    fn oversized_library_files_are_refused_before_reading() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("huge.csv");
        let f = std::fs::File::create(&path).unwrap();
        f.set_len(MAX_CSV_BYTES + 1).unwrap(); // sparse: nothing is written
        drop(f);
        let mut cfg = quick();
        let name = path.to_str().unwrap().to_string();
        cfg.roll_library.file = Some(name.clone());
        let e = RollLibrary::for_config(&cfg).unwrap_err().to_string();
        assert!(
            e.contains(&name) && e.contains(&(MAX_CSV_BYTES + 1).to_string()) && e.contains("64 MiB"),
            "{e}"
        );
    }

    /// A user's file must match its config's `trajectories`, the same
    /// number for every pair; each mistake is named.
    #[test]
    fn a_library_file_must_match_the_configured_trajectory_count() {
        let dir = tempfile::tempdir().unwrap();
        let mut cfg = quick();
        cfg.roll_library.trajectories = 3;
        let csv = RollLibrary::synthesize(&cfg).unwrap().to_csv();
        let write = |name: &str, text: &str| {
            let p = dir.path().join(name);
            std::fs::write(&p, text).unwrap();
            p.to_str().unwrap().to_string()
        };
        let even = write("even.csv", &csv);
        cfg.roll_library.file = Some(even.clone());
        assert!(RollLibrary::for_config(&cfg).is_ok());
        cfg.roll_library.trajectories = 5;
        let e = RollLibrary::for_config(&cfg).unwrap_err().to_string();
        assert!(
            e.contains(&even)
                && e.contains("has 3 trajectories")
                && e.contains("roll_library.trajectories = 5"),
            "{e}"
        );
        // One pair (0 -> 15 deg) loses its trajectory 2.
        let uneven: Vec<&str> = csv.lines().filter(|l| !l.starts_with("0,15,2,")).collect();
        cfg.roll_library.file = Some(write("uneven.csv", &uneven.join("\n")));
        cfg.roll_library.trajectories = 3;
        let e = RollLibrary::for_config(&cfg).unwrap_err().to_string();
        assert!(
            e.contains("counts differ") && e.contains("(0 -> 15 deg) has 2") && e.contains("has 3"),
            "{e}"
        );
    }

    #[test]
    fn a_stored_content_reference_is_not_read_as_a_path() {
        let mut cfg = quick();
        cfg.roll_library.file = Some(format!("{LIBRARY_CONTENT_PREFIX}00ff"));
        let e = RollLibrary::for_config(&cfg).unwrap_err().to_string();
        assert!(e.contains("content hash") && e.contains("path"), "{e}");
    }

    #[test]
    fn reading_a_non_regular_file_is_bounded() {
        // /dev/zero reports no size: the read itself must stop at the limit.
        let e = read_bounded("/dev/zero", 1000).unwrap_err().to_string();
        assert!(e.contains("/dev/zero") && e.contains("1000 bytes"), "{e}");
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("ok.csv");
        std::fs::write(&path, "r_deg,u_deg,traj,t_s,phi_deg\n").unwrap();
        assert!(read_bounded(path.to_str().unwrap(), 1000).is_ok());
    }

    fn with_header(csv: &str, header: &str) -> String {
        format!("{header}\n{csv}")
    }

    /// The metadata header is read, kept and hashed; a file without one
    /// hashes as it always did.
    #[test]
    fn metadata_header_is_parsed_kept_and_hashed() {
        let cfg = quick();
        let lib = RollLibrary::synthesize(&cfg).unwrap();
        let plain = lib.to_csv();
        assert!(plain.starts_with("r_deg,"), "no header written without metadata");
        let h0 = RollLibrary::from_csv(&plain, "plain", &cfg)
            .unwrap()
            .content_hash();
        assert_eq!(h0, lib.content_hash());
        let text = with_header(
            &plain,
            "# recorded for a test\n# tandem-roll-library: aircraft=J3Cub airspeed_mps=18.0 seed=7\n\n# tandem-roll-library: tool=jsbsim-1.3.3",
        );
        let a = RollLibrary::from_csv(&text, "meta", &cfg).unwrap();
        let m = a.metadata();
        assert_eq!(m.get("aircraft").map(String::as_str), Some("J3Cub"));
        assert_eq!(m.get("tool").map(String::as_str), Some("jsbsim-1.3.3"));
        assert_eq!(m.len(), 4);
        assert_eq!(a.recorded_airspeed(), Some(18.0));
        assert_ne!(a.content_hash(), h0, "the header is part of the content");
        // Key order, spacing and free comments are formatting, not content.
        let b = RollLibrary::from_csv(
            &with_header(
                &plain,
                "# tandem-roll-library:   tool=jsbsim-1.3.3 seed=7 airspeed_mps=18.0  aircraft=J3Cub",
            ),
            "meta2",
            &cfg,
        )
        .unwrap();
        assert_eq!(a.content_hash(), b.content_hash());
        // Another value is another library.
        let c = RollLibrary::from_csv(
            &with_header(
                &plain,
                "# tandem-roll-library: tool=jsbsim-1.3.3 seed=8 airspeed_mps=18.0 aircraft=J3Cub",
            ),
            "meta3",
            &cfg,
        )
        .unwrap();
        assert_ne!(a.content_hash(), c.content_hash());
        // A job stores to_csv(): the header and the hash survive it.
        let out = a.to_csv();
        assert!(
            out.starts_with(
                "# tandem-roll-library: aircraft=J3Cub airspeed_mps=18.0 seed=7 tool=jsbsim-1.3.3\nr_deg,"
            ),
            "{out:.120}"
        );
        let back = RollLibrary::from_csv(&out, "back", &cfg).unwrap();
        assert_eq!(back.content_hash(), a.content_hash());
        assert_eq!(back, a);
    }

    #[test]
    fn metadata_header_errors_name_the_line() {
        let plain = RollLibrary::synthesize(&quick()).unwrap().to_csv();
        for (header, what) in [
            ("# tandem-roll-library: aircraft", "not key=value"),
            ("# tandem-roll-library: =J3Cub", "metadata key ``"),
            ("# tandem-roll-library: air speed=3", "not key=value"),
            ("# tandem-roll-library: aircraft=", "empty value"),
            (
                "# tandem-roll-library: airspeed_mps=fast",
                "not a positive number",
            ),
            ("# tandem-roll-library: airspeed_mps=-3", "not a positive number"),
            ("# tandem-roll-library: airspeed_mps=inf", "not a positive number"),
            (
                "# tandem-roll-library: seed=1\n# tandem-roll-library: seed=2",
                "repeated (first on line 1)",
            ),
        ] {
            let e = bad(&with_header(&plain, header));
            let line = header.lines().count();
            assert!(
                e.contains(&format!("line {line}:")) && e.contains(what),
                "{header}: {e}"
            );
        }
        // Metadata below the column header is a data row, refused as before.
        let mut rows: Vec<&str> = plain.lines().collect();
        rows.insert(1, "# tandem-roll-library: seed=1");
        let e = bad(&rows.join("\n"));
        assert!(e.contains("line 2") && e.contains("5 fields"), "{e}");
    }

    fn write_in(dir: &tempfile::TempDir, name: &str, text: &str) -> String {
        let p = dir.path().join(name);
        std::fs::write(&p, text).unwrap();
        p.to_str().unwrap().to_string()
    }

    /// A library recorded at another airspeed than the config's is refused
    /// where a user's config names it, with both numbers.
    #[test]
    fn a_library_recorded_at_another_airspeed_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        let mut cfg = quick();
        let plain = RollLibrary::synthesize(&cfg).unwrap().to_csv();
        cfg.uav.airspeed_mean = 22.0;
        let at = |v: &str| {
            with_header(
                &plain,
                &format!("# tandem-roll-library: aircraft=J3Cub airspeed_mps={v}"),
            )
        };
        cfg.roll_library.file = Some(write_in(&dir, "ok.csv", &at("22.0")));
        let ok = RollLibrary::for_config(&cfg).unwrap();
        assert_eq!(ok.recorded_airspeed(), Some(22.0));
        cfg.roll_library.file = Some(write_in(&dir, "near.csv", &at("22.04")));
        assert!(
            RollLibrary::for_config(&cfg).is_ok(),
            "within {AIRSPEED_TOL_MPS} m/s"
        );
        let path = write_in(&dir, "slow.csv", &at("18.5"));
        cfg.roll_library.file = Some(path.clone());
        let e = RollLibrary::for_config(&cfg).unwrap_err().to_string();
        assert!(
            e.contains(&path)
                && e.contains("airspeed_mps = 18.5 m/s")
                && e.contains("uav.airspeed_mean = 22 m/s"),
            "{e}"
        );
        cfg.roll_library.file = Some(write_in(&dir, "off.csv", &at("22.06")));
        let e = RollLibrary::for_config(&cfg).unwrap_err().to_string();
        assert!(e.contains("22.06") && e.contains("0.05 m/s"), "{e}");
        // Without the header (or without the key) nothing is checked, and
        // the hash is the synthetic library's.
        cfg.roll_library.file = Some(write_in(&dir, "plain.csv", &plain));
        let mut synth_cfg = quick();
        synth_cfg.roll_library.file = None;
        assert_eq!(
            RollLibrary::for_config(&cfg).unwrap().content_hash(),
            RollLibrary::synthesize(&synth_cfg).unwrap().content_hash()
        );
        cfg.roll_library.file = Some(write_in(
            &dir,
            "nokey.csv",
            &with_header(&plain, "# tandem-roll-library: aircraft=X"),
        ));
        assert!(RollLibrary::for_config(&cfg).is_ok());
    }

    /// With `file` set, a synthesis field away from its default would be
    /// ignored: refused, naming each field; the defaults (every preset's
    /// values) pass.
    #[test]
    fn synthesis_fields_set_beside_a_file_are_refused() {
        let base = Config::preset(DEFAULT_PRESET).unwrap().roll_library;
        for name in crate::model::config::PRESETS {
            let mut p = Config::preset(name).unwrap().roll_library;
            (p.file, p.trajectories) = (None, base.trajectories);
            assert_eq!(p, base, "preset {name}: the synthesis defaults are one set");
        }
        let dir = tempfile::tempdir().unwrap();
        let mut cfg = quick();
        let path = write_in(
            &dir,
            "rolls.csv",
            &RollLibrary::synthesize(&cfg).unwrap().to_csv(),
        );
        cfg.roll_library.file = Some(path.clone());
        assert!(RollLibrary::for_config(&cfg).is_ok());
        type Edit = fn(&mut Config);
        let edits: [(&str, Edit); 7] = [
            ("roll_library.wn = [3, 5.5] (default [3.5, 5.5])", |c| {
                c.roll_library.wn[0] = 3.0
            }),
            ("roll_library.zeta = [0.6, 0.9] (default [0.6, 1])", |c| {
                c.roll_library.zeta[1] = 0.9
            }),
            ("roll_library.gust_tau = 0.4 (default 0.5)", |c| {
                c.roll_library.gust_tau = 0.4
            }),
            ("roll_library.gust_std_deg = 0 (default 20)", |c| {
                c.roll_library.gust_std_deg = 0.0
            }),
            ("roll_library.integration_dt = 0.005 (default 0.01)", |c| {
                c.roll_library.integration_dt = 0.005
            }),
            ("roll_library.grid_dt = 0.02 (default 0.05)", |c| {
                c.roll_library.grid_dt = 0.02
            }),
            ("roll_library.settle_tol_deg = 2 (default 3)", |c| {
                c.roll_library.settle_tol_deg = 2.0
            }),
        ];
        for (what, edit) in edits {
            let mut c = cfg.clone();
            edit(&mut c);
            let e = RollLibrary::for_config(&c).unwrap_err().to_string();
            assert!(
                e.contains(&path) && e.contains(what) && e.contains("not used"),
                "{what}: {e}"
            );
            // The synthetic library takes the same field.
            c.roll_library.file = None;
            assert!(RollLibrary::for_config(&c).is_ok(), "{what}");
        }
        let mut c = cfg.clone();
        c.roll_library.gust_tau = 0.4;
        c.roll_library.grid_dt = 0.02;
        let e = RollLibrary::for_config(&c).unwrap_err().to_string();
        assert!(
            e.contains("gust_tau = 0.4") && e.contains("grid_dt = 0.02") && e.contains("are set"),
            "{e}"
        );
    }
}
