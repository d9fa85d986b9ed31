//! UAV kinematics over one hold period (SPEC 2.1) and its one-step sampler.
//!
//! Heading obeys `dpsi/dt = -(g/s) tan phi(t)`, so with
//! `Phi(t) = ∫_0^t tan phi` the heading change is exactly `-(g/s) Phi(Ts)`
//! and the body-frame displacement is `D(s) = s ∫_0^Ts exp(-i (g/s) Phi(t)) dt`.
//! `D` is smooth in the airspeed `s`, and `s` lives on the bounded support of
//! its triangle law, so per library trajectory we store a Chebyshev
//! interpolant of `D` in `s` (degree [`DEGREE`]): one step then costs two
//! short Horner evaluations and a rotation. `tests::table_matches_fine_reference`
//! bounds the error against a fine RK4 integration.

use crate::model::config::Config;
use crate::model::roll::{RollIndex, RollLibrary, RollSet, RollTrajectory};
use crate::num::rng::Stream;
use crate::num::trig::{cos, ln, sin_cos, tan};

/// Degree of the airspeed interpolant of the displacement. Measured error
/// against the RK4 reference at the paper preset (test
/// `table_matches_fine_reference`): 5e-5 m at degree 3, 3e-6 m at 4,
/// 5e-10 m at 7; the requirement is 1e-2 m, so 3 keeps the hot loop short.
pub const DEGREE: usize = 3;
const NC: usize = DEGREE + 1;

/// Precomputed effect of one library trajectory: displacement coefficients
/// in the normalised airspeed `x ∈ [-1, 1]`, and `Phi(Ts)`.
#[derive(Debug, Clone, Copy)]
#[repr(C)]
pub struct StepTable {
    pub dx: [f64; NC],
    pub dy: [f64; NC],
    pub tan_integral: f64,
}

/// A UAV's state in some planar frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct UavPose {
    pub x: f64,
    pub y: f64,
    /// Heading, rad, counter-clockwise from the frame's x-axis.
    pub psi: f64,
    /// Roll state `r` (the previous setpoint).
    pub roll: RollIndex,
}

/// The sampled outcome of one step in the UAV's own start frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BodyStep {
    pub dx: f64,
    pub dy: f64,
    pub dpsi: f64,
}

/// A sampled step before the heading change is formed.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Displacement {
    pub dx: f64,
    pub dy: f64,
    pub tan_integral: f64,
    pub airspeed: f64,
}

/// One UAV's transition law: roll library tables plus the airspeed law.
#[derive(Debug, Clone)]
pub struct UavModel {
    pub rolls: RollSet,
    gravity: f64,
    s_lo: f64,
    s_hi: f64,
    s_mid: f64,
    inv_half: f64,
    /// Per pair slot: offset into `tables` and count.
    slots: Vec<(u32, u32)>,
    tables: Vec<StepTable>,
}

impl UavModel {
    pub fn new(cfg: &Config, lib: &RollLibrary) -> Self {
        let u = &cfg.uav;
        let half_width = u.airspeed_std * 6f64.sqrt();
        let (s_lo, s_hi) = (u.airspeed_mean - half_width, u.airspeed_mean + half_width);
        // A degenerate (deterministic) airspeed still gets a valid map.
        let half = (0.5 * (s_hi - s_lo)).max(1e-9);
        let s_mid = 0.5 * (s_lo + s_hi);
        let mut slots = vec![(0u32, 0u32); 3 * lib.rolls.len()];
        let mut tables = Vec::new();
        for (r, uu) in lib.rolls.pairs() {
            let trs = lib.trajectories(r, uu);
            slots[RollSet::pair_slot(r, uu)] = (tables.len() as u32, trs.len() as u32);
            for tr in trs {
                tables.push(build_table(tr, lib.ts, u.gravity, s_mid, half));
            }
        }
        UavModel {
            rolls: lib.rolls.clone(),
            gravity: u.gravity,
            s_lo,
            s_hi,
            s_mid,
            inv_half: 1.0 / half,
            slots,
            tables,
        }
    }

    /// Airspeed support `[s_lo, s_hi]`.
    pub fn airspeed_support(&self) -> (f64, f64) {
        (self.s_lo, self.s_hi)
    }

    /// Tables of the trajectories of pair (r, u).
    #[inline(always)]
    pub fn tables(&self, r: RollIndex, u: RollIndex) -> &[StepTable] {
        let (o, n) = self.slots[RollSet::pair_slot(r, u)];
        &self.tables[o as usize..(o + n) as usize]
    }

    /// The body-frame step for a given trajectory table and airspeed.
    #[inline(always)]
    pub fn body_step(&self, t: &StepTable, s: f64) -> BodyStep {
        let d = self.displacement(t, s);
        BodyStep {
            dx: d.dx,
            dy: d.dy,
            dpsi: self.heading_change(d.tan_integral, d.airspeed),
        }
    }

    /// Draws (trajectory, airspeed) in that order and returns the body step.
    #[inline(always)]
    pub fn sample_body_step(&self, r: RollIndex, u: RollIndex, rng: &mut Stream) -> BodyStep {
        let d = self.sample_displacement(r, u, rng);
        BodyStep {
            dx: d.dx,
            dy: d.dy,
            dpsi: self.heading_change(d.tan_integral, d.airspeed),
        }
    }

    /// The random part of a step without the heading division, which the
    /// kernel defers to its vectorised pass.
    #[inline(always)]
    pub fn sample_displacement(&self, r: RollIndex, u: RollIndex, rng: &mut Stream) -> Displacement {
        let tabs = self.tables(r, u);
        let t = &tabs[rng.below(tabs.len())];
        let s = rng.triangle(self.s_lo, self.s_hi);
        self.displacement(t, s)
    }

    #[inline(always)]
    fn displacement(&self, t: &StepTable, s: f64) -> Displacement {
        let x = (s - self.s_mid) * self.inv_half;
        Displacement {
            dx: horner(&t.dx, x),
            dy: horner(&t.dy, x),
            tan_integral: t.tan_integral,
            airspeed: s,
        }
    }

    /// `dpsi = -(g / s) Phi(Ts)`.
    #[inline(always)]
    pub fn heading_change(&self, tan_integral: f64, s: f64) -> f64 {
        -self.gravity / s * tan_integral
    }

    /// One step of a UAV pose under setpoint `u`; `u` must be in `U(r)`.
    pub fn step(&self, p: UavPose, u: RollIndex, rng: &mut Stream) -> UavPose {
        let b = self.sample_body_step(p.roll, u, rng);
        let (sn, cs) = sin_cos(p.psi);
        UavPose {
            x: p.x + cs * b.dx - sn * b.dy,
            y: p.y + sn * b.dx + cs * b.dy,
            psi: crate::num::trig::wrap_angle(p.psi + b.dpsi),
            roll: u,
        }
    }
}

#[inline(always)]
fn horner(c: &[f64; NC], x: f64) -> f64 {
    let mut acc = c[NC - 1];
    for k in (0..NC - 1).rev() {
        acc = acc * x + c[k];
    }
    acc
}

/// `∫ tan(phi)` over a segment where phi moves linearly from `a` to `b` in time `h`.
fn tan_segment(a: f64, b: f64, h: f64) -> f64 {
    let d = b - a;
    if d.abs() < 1e-7 {
        // Midpoint tan; the neglected term is O(d^2) relative.
        h * tan(0.5 * (a + b))
    } else {
        h * (ln(cos(a)) - ln(cos(b))) / d
    }
}

/// Sub-intervals per library grid interval in the quadrature of `D(s)`.
const QUAD_SUB: usize = 16;

/// `Phi(t)` sampled on the fine quadrature grid of a trajectory (exact for
/// the piecewise-linear roll model).
fn tan_integral_fine(tr: &RollTrajectory) -> (Vec<f64>, f64) {
    let h = tr.dt / QUAD_SUB as f64;
    let phi = tr.phi_rad();
    let mut out = Vec::with_capacity((phi.len() - 1) * QUAD_SUB + 1);
    let mut acc = 0.0;
    out.push(0.0);
    for w in phi.windows(2) {
        for j in 0..QUAD_SUB {
            let a = w[0] + (w[1] - w[0]) * j as f64 / QUAD_SUB as f64;
            let b = w[0] + (w[1] - w[0]) * (j + 1) as f64 / QUAD_SUB as f64;
            acc += tan_segment(a, b, h);
            out.push(acc);
        }
    }
    (out, h)
}

/// Body-frame displacement after the period at airspeed `s` (Simpson's rule
/// on the fine grid: the integrand is smooth inside each library interval).
fn displacement(phi_int: &[f64], h: f64, g: f64, s: f64) -> (f64, f64) {
    let n = phi_int.len() - 1; // even: QUAD_SUB is even
    let (mut cx, mut cy) = (0.0, 0.0);
    for (i, p) in phi_int.iter().enumerate() {
        let w = if i == 0 || i == n {
            1.0
        } else if i % 2 == 1 {
            4.0
        } else {
            2.0
        };
        let (sn, cs) = sin_cos(-g / s * p);
        cx += w * cs;
        cy += w * sn;
    }
    (s * cx * h / 3.0, s * cy * h / 3.0)
}

fn build_table(tr: &RollTrajectory, ts: f64, g: f64, s_mid: f64, half: f64) -> StepTable {
    debug_assert!((tr.dt * (tr.phi_deg.len() - 1) as f64 - ts).abs() < 1e-6 * ts);
    let (phi_int, h) = tan_integral_fine(tr);
    // Chebyshev interpolation at the first-kind nodes, then conversion of the
    // Chebyshev series to monomials in x (well conditioned at this degree).
    let nodes: Vec<f64> = (0..NC)
        .map(|k| cos(std::f64::consts::PI * (k as f64 + 0.5) / NC as f64))
        .collect();
    let vals: Vec<(f64, f64)> = nodes
        .iter()
        .map(|&x| displacement(&phi_int, h, g, s_mid + half * x))
        .collect();
    let mut cheb = [[0.0f64; 2]; NC];
    for (j, c) in cheb.iter_mut().enumerate() {
        let scale = if j == 0 { 1.0 } else { 2.0 } / NC as f64;
        for (k, v) in vals.iter().enumerate() {
            let tj = cos(j as f64 * std::f64::consts::PI * (k as f64 + 0.5) / NC as f64);
            c[0] += scale * v.0 * tj;
            c[1] += scale * v.1 * tj;
        }
    }
    let mono = cheb_to_monomial();
    let mut dx = [0.0; NC];
    let mut dy = [0.0; NC];
    for (j, c) in cheb.iter().enumerate() {
        for p in 0..NC {
            dx[p] += c[0] * mono[j][p];
            dy[p] += c[1] * mono[j][p];
        }
    }
    StepTable {
        dx,
        dy,
        tan_integral: *phi_int.last().unwrap_or(&0.0),
    }
}

/// Monomial coefficients of the Chebyshev polynomials `T_0..T_DEGREE`.
fn cheb_to_monomial() -> [[f64; NC]; NC] {
    let mut t = [[0.0; NC]; NC];
    t[0][0] = 1.0;
    if NC > 1 {
        t[1][1] = 1.0;
    }
    for j in 2..NC {
        for p in 0..NC {
            let up = if p > 0 { 2.0 * t[j - 1][p - 1] } else { 0.0 };
            t[j][p] = up - t[j - 2][p];
        }
    }
    t
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::num::rng::Purpose;

    fn setup() -> (Config, RollLibrary, UavModel) {
        let mut cfg = Config::preset("paper").unwrap();
        cfg.roll_library.trajectories = 20;
        let lib = RollLibrary::synthesize(&cfg).unwrap();
        let m = UavModel::new(&cfg, &lib);
        (cfg, lib, m)
    }

    /// RK4 on (x, y, psi) with the interpolated roll, step `dt`.
    fn reference(tr: &RollTrajectory, ts: f64, g: f64, s: f64, dt: f64) -> (f64, f64, f64) {
        let n = (ts / dt).round() as usize;
        let f = |t: f64, psi: f64| (s * psi.cos(), s * psi.sin(), -g / s * tr.at(t).tan());
        let (mut x, mut y, mut psi) = (0.0, 0.0, 0.0);
        for i in 0..n {
            let t = i as f64 * dt;
            let k1 = f(t, psi);
            let k2 = f(t + dt / 2.0, psi + dt / 2.0 * k1.2);
            let k3 = f(t + dt / 2.0, psi + dt / 2.0 * k2.2);
            let k4 = f(t + dt, psi + dt * k3.2);
            x += dt / 6.0 * (k1.0 + 2.0 * k2.0 + 2.0 * k3.0 + k4.0);
            y += dt / 6.0 * (k1.1 + 2.0 * k2.1 + 2.0 * k3.1 + k4.1);
            psi += dt / 6.0 * (k1.2 + 2.0 * k2.2 + 2.0 * k3.2 + k4.2);
        }
        (x, y, psi)
    }

    #[test]
    fn table_matches_fine_reference() {
        // Requirement: below 1 cm and 1e-4 rad per step against a fine
        // integration. The RK4 reference uses dt = 1e-4 s (its own error is
        // far below 1e-6 m); airspeeds include both ends of the support.
        let (cfg, lib, m) = setup();
        let (lo, hi) = m.airspeed_support();
        let mut worst = (0.0f64, 0.0f64);
        let mut rng = Stream::new(1, Purpose::Test, &[]);
        for (r, u) in lib.rolls.pairs() {
            for (j, tr) in lib.trajectories(r, u).iter().enumerate().take(4) {
                for s in [lo, hi, rng.uniform_in(lo, hi)] {
                    let b = m.body_step(&m.tables(r, u)[j], s);
                    let (x, y, psi) = reference(tr, cfg.timing.ts, cfg.uav.gravity, s, 1e-4);
                    worst.0 = worst.0.max(((b.dx - x).powi(2) + (b.dy - y).powi(2)).sqrt());
                    worst.1 = worst.1.max((b.dpsi - psi).abs());
                }
            }
        }
        eprintln!("table error vs RK4: {:.3e} m, {:.3e} rad", worst.0, worst.1);
        assert!(worst.0 < 0.01, "position error {} m", worst.0);
        assert!(worst.1 < 1e-4, "heading error {} rad", worst.1);
    }

    #[test]
    fn straight_flight_is_exact() {
        // Zero roll throughout: displacement s * Ts straight ahead.
        let cfg = Config::preset("paper").unwrap();
        let tr = RollTrajectory {
            dt: 0.05,
            phi_deg: vec![0.0; 41],
        };
        let t = build_table(&tr, 2.0, cfg.uav.gravity, 18.0, 2.0);
        for x in [-1.0, 0.0, 0.5, 1.0] {
            let s = 18.0 + 2.0 * x;
            assert!((horner(&t.dx, x) - 2.0 * s).abs() < 1e-9);
            assert!(horner(&t.dy, x).abs() < 1e-12);
        }
        assert_eq!(t.tan_integral, 0.0);
    }

    /// The pose at the origin heading east with roll `r`.
    fn at_origin(r: RollIndex) -> UavPose {
        UavPose {
            x: 0.0,
            y: 0.0,
            psi: 0.0,
            roll: r,
        }
    }

    /// Mean and covariance of the one-step (x, y, psi) distribution.
    fn moments(m: &UavModel, r: RollIndex, u: RollIndex, n: usize, seed: u64) -> ([f64; 3], [f64; 3]) {
        let mut rng = Stream::new(seed, Purpose::Test, &[]);
        let mut s = [0.0; 3];
        let mut s2 = [0.0; 3];
        for _ in 0..n {
            let p = m.step(at_origin(r), u, &mut rng);
            for (k, v) in [p.x, p.y, p.psi].into_iter().enumerate() {
                s[k] += v;
                s2[k] += v * v;
            }
        }
        let mean = s.map(|v| v / n as f64);
        let var = [0, 1, 2].map(|k| s2[k] / n as f64 - mean[k] * mean[k]);
        (mean, var)
    }

    #[test]
    fn reflection_symmetry_of_one_step_distribution() {
        // Mirroring roll and setpoint mirrors the law: y and psi flip sign,
        // x keeps it. The synthetic library is not exactly mirror-symmetric
        // (independent draws per pair), so the moments agree within Monte
        // Carlo error of the *library* plus the sampling: we use a large
        // library (N_phi = 400) and n = 40,000 samples; tolerance is 5
        // combined standard errors sqrt(var/n_lib + var/n_lib) + sampling.
        let mut cfg = Config::preset("paper").unwrap();
        cfg.roll_library.trajectories = 400;
        let lib = RollLibrary::synthesize(&cfg).unwrap();
        let m = UavModel::new(&cfg, &lib);
        let n = 40_000;
        for (r, u) in [(2u8, 3u8), (1, 0), (3, 3), (4, 3)] {
            let (ma, va) = moments(&m, r, u, n, 11);
            let (mb, vb) = moments(&m, m.rolls.mirror(r), m.rolls.mirror(u), n, 12);
            for k in 0..3 {
                let sign = if k == 0 { 1.0 } else { -1.0 };
                let se = ((va[k] + vb[k]) * (1.0 / n as f64 + 1.0 / 400.0)).sqrt();
                assert!(
                    (ma[k] - sign * mb[k]).abs() < 5.0 * se + 1e-12,
                    "pair ({r},{u}) coord {k}: {} vs {} (se {se})",
                    ma[k],
                    sign * mb[k]
                );
            }
        }
    }

    #[test]
    fn mirrored_library_gives_exactly_mirrored_steps() {
        // With a library built mirror-symmetric by construction, the same
        // draws give exactly mirrored outcomes: the model itself has the
        // reflection symmetry SPEC 6 relies on.
        let (cfg, lib, _) = setup();
        let mut csv = String::from("r_deg,u_deg,traj,t_s,phi_deg\n");
        let rolls = &lib.rolls;
        for (r, u) in rolls.pairs() {
            // Take (r, u) with r <= 0 side's trajectories; mirror for the rest.
            let (src_r, src_u, sign) = if rolls.deg(r) < 0.0 || (rolls.deg(r) == 0.0 && rolls.deg(u) <= 0.0) {
                (r, u, 1.0)
            } else {
                (rolls.mirror(r), rolls.mirror(u), -1.0)
            };
            for (j, tr) in lib.trajectories(src_r, src_u).iter().enumerate() {
                for (i, p) in tr.phi_deg.iter().enumerate() {
                    csv.push_str(&format!(
                        "{},{},{},{},{}\n",
                        rolls.deg(r),
                        rolls.deg(u),
                        j,
                        i as f64 * tr.dt,
                        sign * p
                    ));
                }
            }
        }
        let sym = RollLibrary::from_csv(&csv, "mirror", &cfg).unwrap();
        let m = UavModel::new(&cfg, &sym);
        for (r, u) in [(1u8, 0u8), (2, 1), (1, 2), (3, 4)] {
            let mut a = Stream::new(9, Purpose::Test, &[]);
            let mut b = Stream::new(9, Purpose::Test, &[]);
            for _ in 0..100 {
                let p = m.step(at_origin(r), u, &mut a);
                let q = m.step(at_origin(rolls.mirror(r)), rolls.mirror(u), &mut b);
                assert!(
                    (p.x - q.x).abs() < 1e-9 && (p.y + q.y).abs() < 1e-9 && (p.psi + q.psi).abs() < 1e-12
                );
            }
        }
    }
}
