//! Coordinated standoff tracking (SPEC 7): the classical baseline.
//!
//! Each UAV follows Lawrence's Lyapunov guidance vector field toward a
//! circle about the moving target, as used by Frew, Lawrence & Morris,
//! "Coordinated standoff tracking of moving targets using Lyapunov guidance
//! vector fields", J. Guidance, Control, and Dynamics 31(2), 2008. With
//! `(x, y)` the UAV's position relative to the target, `r = |(x, y)|` and
//! `rd` the desired radius, the field (their eq. 3) is
//!
//! ```text
//! f(x, y) = -v0 / (r (r^2 + rd^2)) [ x (r^2 - rd^2) + y (2 r rd) ]
//!                                  [ y (r^2 - rd^2) - x (2 r rd) ]
//! ```
//!
//! with `|f| = v0`: it spirals into the circle `r = rd` and circulates on it
//! counter-clockwise (so both UAVs orbit to the left, negative roll).
//!
//! Target velocity compensation (their sec. III.B): the field is the
//! desired velocity *relative to the target*, so the commanded inertial
//! velocity is `V = v0 ĝ + v_t` with `ĝ = f / v0` and `v_t` the target's
//! velocity, `v0 >= 0` chosen so that `|V|` equals the UAV airspeed `s`:
//! `v0 = -ĝ·v_t + sqrt((ĝ·v_t)^2 + s^2 - |v_t|^2)` (real when `s > |v_t|`,
//! which holds at every speed of both presets; otherwise `v0 = 0`). The
//! desired course is `psi_d = atan2(V)`. Everything is computed in the
//! target's frame (`v_t = (v, 0)`): the field is rotation-equivariant and
//! course errors do not depend on the frame.
//!
//! Heading rate command: `psi_dot = d psi_d / dt + k_psi wrap(psi_d - psi)`,
//! the feed-forward being the rate of change of `psi_d` along the current
//! relative velocity (a finite difference over [`FEEDFORWARD_DT`]). The
//! model's `dpsi/dt = -(g / s) tan phi` (SPEC 2.1: positive roll turns
//! clockwise) gives the bank command `phi = atan(-s psi_dot / g)`, clipped
//! to the roll set's range, and the setpoint is the element of `U(r)`
//! nearest to it.
//!
//! Phase control. Airspeed is not a control here, so instead of the paper's
//! speed loop the two UAVs' circle radii are adjusted. Around a moving
//! target at constant airspeed the relative speed along the circle varies
//! between `s - v` and `s + v`, so no constant bearing difference can be
//! held; what two UAVs on the same circle do hold is their *orbital phase*
//! difference, the phase being the share of an orbit's flight time from
//! bearing 0 (target heading) to the UAV's bearing `theta`:
//! `Phi(theta) = 2 pi T(theta) / T(2 pi)` with, on the circle (relative
//! speed `v0 = v sin theta + sqrt(s^2 - v^2 cos^2 theta)` from the
//! compensation above),
//! `T(theta) ∝ ∫_0^theta dθ / v0 = [∫_0^theta sqrt(s^2 - v^2 cos^2) + v (cos theta - 1)] / (s^2 - v^2)`.
//! For a stationary target `Phi = theta`, the classical 90 deg separation.
//! The phase error is `e = d - sign(d) pi/2`, `d = wrap(Phi_1 - Phi_2)` (the
//! nearer of the two quarter-orbit configurations). A larger radius means a
//! lower angular rate, so the UAV that is ahead widens its circle:
//! `rd_1 = rho_s (1 + clamp(k_phase e, 0, m))`,
//! `rd_2 = rho_s (1 + clamp(-k_phase e, 0, m))`. Radii never go below
//! `rho_s`: by default that is the minimum feasible radius, below which the
//! guidance cannot be flown.
//!
//! Gains (`[standoff]`): `heading_gain` 0.5 1/s and `phase_gain` 0.3 came
//! from a sweep on the noiseless model at target speeds 4.5 to 12 m/s;
//! above about 0.7 1/s the 2 s hold makes the heading loop oscillate.
//!
//! Machine-independent arithmetic: the decision feeds the next state, so
//! its transcendentals come from `trig`/libm like the models' (ARCHITECTURE).
//!
//! Radius. SPEC 7 gives the minimum feasible radius `(v + s)^2 / (g tan
//! phi_max)`: the largest speed relative to the target is the airspeed plus
//! the target speed, and the orbit must be flyable at the bank limit. Here
//! `v` is the target's *current* speed (part of the state, and it changes
//! slowly: at most `alpha Ts` = 1 m/s a step), `s = mu_s` (the airspeed's
//! spread is a few percent) and `phi_max` the largest roll of `C`: from
//! `(4.5 + 18)^2 / (9.81 tan 30°) ≈ 89 m` at `v_min` to `≈ 164 m` at `v_max`
//! with the paper's numbers. Using the worst case `v_max` at every speed
//! would make the baseline needlessly weak (about 230 m^2 on the circle at
//! 164 m, against about 50 m^2 at 89 m); set `[standoff] radius` to fly one
//! fixed radius instead.

use crate::model::config::Config;
use crate::model::roll::{RollIndex, RollSet};
use crate::model::state::{JointAction, State, UavRel};
use crate::num::trig::wrap_angle;
use crate::num::trig::{atan2, sin_cos, tan};
use crate::strategy::Strategy;
use std::f64::consts::{FRAC_PI_2, PI, TAU};

/// Time step of the finite-difference feed-forward of the course, s.
pub const FEEDFORWARD_DT: f64 = 0.1;

/// Simpson intervals per half orbit of the orbital-phase integral (its
/// error is far below a degree of phase).
pub const ORBIT_QUADRATURE: usize = 32;

/// The standoff strategy: deterministic, no draws of its own.
#[derive(Debug, Clone)]
pub struct StandoffStrategy {
    pub rolls: RollSet,
    pub gravity: f64,
    /// Airspeed the guidance assumes (`mu_s`), m/s.
    pub airspeed: f64,
    /// Bank limit `phi_max` (the largest roll of `C`), rad.
    pub phi_max: f64,
    /// A fixed `rho_s` (config `standoff.radius`), m; `None`: the minimum
    /// feasible radius at the current target speed.
    pub fixed_radius: Option<f64>,
    /// Largest target speed (for [`Self::max_radius`]), m/s.
    pub v_max: f64,
    pub phase_gain: f64,
    pub max_radius_change: f64,
    /// `k_psi`, 1/s.
    pub heading_gain: f64,
}

/// The guidance quantities behind one decision (for tests and plots).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Guidance {
    /// Phase error `e`, rad.
    pub phase_error: f64,
    /// Commanded radii `rd_j`, m.
    pub radius: [f64; 2],
    /// Desired courses relative to the target heading, rad.
    pub course: [f64; 2],
    /// Commanded heading rates, rad/s.
    pub heading_rate: [f64; 2],
    /// Bank commands before quantisation, rad (positive = right wing down).
    pub bank: [f64; 2],
    /// The setpoints chosen.
    pub action: JointAction,
}

/// `(v + s)^2 / (g tan(phi_max))`, m (SPEC 7).
pub fn min_feasible_radius(v: f64, s: f64, gravity: f64, phi_max: f64) -> f64 {
    (v + s).powi(2) / (gravity * tan(phi_max))
}

/// The largest roll magnitude of the roll set, rad.
fn phi_max(cfg: &Config) -> f64 {
    cfg.uav
        .roll_set_deg
        .iter()
        .fold(0.0f64, |m, d| m.max(d.abs()))
        .to_radians()
}

/// The largest orbit radius the standoff guidance of `cfg` ever commands
/// (the nominal radius at the target's top speed, widened by the largest
/// phase correction), m: from the config alone, so what sizes a figure
/// need not build a strategy.
pub fn max_commanded_radius(cfg: &Config) -> f64 {
    let nominal = cfg.standoff.radius.unwrap_or_else(|| {
        min_feasible_radius(
            cfg.target.v_max,
            cfg.uav.airspeed_mean,
            cfg.uav.gravity,
            phi_max(cfg),
        )
    });
    nominal * (1.0 + cfg.standoff.max_radius_change)
}

impl StandoffStrategy {
    /// From a validated config.
    pub fn new(cfg: &Config) -> Self {
        StandoffStrategy {
            rolls: RollSet::from_config(cfg),
            gravity: cfg.uav.gravity,
            airspeed: cfg.uav.airspeed_mean,
            phi_max: phi_max(cfg),
            fixed_radius: cfg.standoff.radius,
            v_max: cfg.target.v_max,
            phase_gain: cfg.standoff.phase_gain,
            max_radius_change: cfg.standoff.max_radius_change,
            heading_gain: cfg.standoff.heading_gain,
        }
    }

    /// The nominal radius `rho_s` at target speed `v`, m.
    pub fn radius(&self, v: f64) -> f64 {
        self.fixed_radius
            .unwrap_or_else(|| min_feasible_radius(v, self.airspeed, self.gravity, self.phi_max))
    }

    /// Unit field direction `ĝ` at relative position (x, y) for radius `rd`.
    fn field_direction(x: f64, y: f64, rd: f64) -> (f64, f64) {
        let r2 = x * x + y * y;
        let r = r2.sqrt();
        if r < 1e-9 {
            // Directly overhead the field is undefined; any direction leads out.
            return (1.0, 0.0);
        }
        let k = -1.0 / (r * (r2 + rd * rd));
        let (a, b) = (r2 - rd * rd, 2.0 * r * rd);
        (k * (x * a + y * b), k * (y * a - x * b))
    }

    /// Desired course relative to the target heading at (x, y), rad.
    fn desired_course(&self, x: f64, y: f64, rd: f64, v: f64) -> f64 {
        let (gx, gy) = Self::field_direction(x, y, rd);
        let s = self.airspeed;
        // |v0 ĝ + (v, 0)| = s.
        let gv = gx * v;
        let disc = gv * gv + s * s - v * v;
        let v0 = if disc > 0.0 {
            (-gv + disc.sqrt()).max(0.0)
        } else {
            0.0
        };
        atan2(v0 * gy, v0 * gx + v)
    }

    /// Orbital phase of bearing `theta` (rad, from the target's heading)
    /// on the guidance circle at target speed `v`, in [0, 2 pi): the
    /// fraction of an orbit's *time* spent getting there from `theta = 0`,
    /// times 2 pi. See the module documentation.
    pub fn orbital_phase(&self, theta: f64, v: f64) -> f64 {
        let tau = |t: f64| self.orbit_time(t, v);
        let theta = theta.rem_euclid(TAU);
        (TAU * tau(theta) / tau(TAU)).clamp(0.0, TAU)
    }

    /// `(s^2 - v^2) * time / r` to fly from bearing 0 to `theta` in [0, 2 pi]:
    /// `∫_0^theta sqrt(s^2 - v^2 cos^2) + v (cos theta - 1)`, the integral
    /// by composite Simpson (the integrand is smooth and pi-periodic).
    fn orbit_time(&self, theta: f64, v: f64) -> f64 {
        let s2 = self.airspeed * self.airspeed;
        let v = v.min(0.999 * self.airspeed);
        let f = |t: f64| {
            let c = crate::num::trig::cos(t);
            (s2 - v * v * c * c).sqrt()
        };
        let n = 2 * (1 + (theta / PI * ORBIT_QUADRATURE as f64) as usize / 2).max(1);
        let h = theta / n as f64;
        let mut acc = f(0.0) + f(theta);
        for k in 1..n {
            acc += if k % 2 == 1 { 4.0 } else { 2.0 } * f(k as f64 * h);
        }
        acc * h / 3.0 + v * (crate::num::trig::cos(theta) - 1.0)
    }

    /// Phase error `e` of a state, rad: the orbital-phase difference minus
    /// the nearer of `± pi/2`.
    pub fn phase_error(&self, s: &State) -> f64 {
        let [a, b] = s.uav;
        let phase = |u: UavRel| self.orbital_phase(atan2(u.y, u.x), s.v);
        let d = wrap_angle(phase(a) - phase(b));
        let target = if d >= 0.0 { FRAC_PI_2 } else { -FRAC_PI_2 };
        d - target
    }

    /// Every quantity of the guidance law at a state.
    pub fn guidance(&self, s: &State) -> Guidance {
        let e = self.phase_error(s);
        let m = self.max_radius_change;
        let rho_s = self.radius(s.v);
        let widen = |x: f64| rho_s * (1.0 + (self.phase_gain * x).clamp(0.0, m));
        let radius = [widen(e), widen(-e)];
        let phi_max = self.phi_max;
        let mut course = [0.0; 2];
        let mut heading_rate = [0.0; 2];
        let mut bank = [0.0; 2];
        let mut action = [0; 2];
        for j in 0..2 {
            let u: UavRel = s.uav[j];
            let rd = radius[j];
            let psi_d = self.desired_course(u.x, u.y, rd, s.v);
            // Feed-forward: the course the field asks for a moment later
            // along the current relative velocity.
            let (sp, cp) = sin_cos(u.psi);
            let dt = FEEDFORWARD_DT;
            let (xn, yn) = (
                u.x + dt * (self.airspeed * cp - s.v),
                u.y + dt * self.airspeed * sp,
            );
            let ff = wrap_angle(self.desired_course(xn, yn, rd, s.v) - psi_d) / dt;
            let rate = ff + self.heading_gain * wrap_angle(psi_d - u.psi);
            let phi = libm::atan(-self.airspeed * rate / self.gravity).clamp(-phi_max, phi_max);
            course[j] = psi_d;
            heading_rate[j] = rate;
            bank[j] = phi;
            action[j] = self.nearest_allowed(u.roll, phi);
        }
        Guidance {
            phase_error: e,
            radius,
            course,
            heading_rate,
            bank,
            action: JointAction(action),
        }
    }

    /// The setpoint of `U(r)` nearest to `phi` (rad); ties go to the
    /// smaller change from `r`.
    fn nearest_allowed(&self, r: RollIndex, phi: f64) -> RollIndex {
        let mut best = (r, (self.rolls.rad(r) - phi).abs());
        for u in self.rolls.allowed(r) {
            let d = (self.rolls.rad(u) - phi).abs();
            if d < best.1 - 1e-12 {
                best = (u, d);
            }
        }
        best.0
    }
}

impl Strategy for StandoffStrategy {
    fn name(&self) -> &str {
        "standoff"
    }
    fn decide(&self, s: &State, _run: u64, _step: usize) -> JointAction {
        self.guidance(s).action
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::kernel::TransitionKernel;
    use crate::model::roll::RollLibrary;
    use crate::num::rng::{Purpose, Stream};
    use crate::strategy::closed_loop::run_closed_loop;

    /// The quick preset made noiseless: one roll trajectory per pair with a
    /// fixed second-order response and no gust, a constant airspeed, and a
    /// target whose acceleration and turn-rate bounds are negligible (the
    /// config requires them positive), at constant speed `v`.
    fn noiseless(v: f64) -> (Config, TransitionKernel) {
        let mut cfg = Config::preset("quick").unwrap();
        cfg.roll_library.trajectories = 1;
        cfg.roll_library.wn = [4.5, 4.5];
        cfg.roll_library.zeta = [0.8, 0.8];
        cfg.roll_library.gust_std_deg = 0.0;
        cfg.uav.airspeed_std = 0.0;
        cfg.target.accel_max = 1e-12;
        cfg.target.turn_rate_max = 1e-12;
        cfg.target.v_min = v;
        cfg.target.v_max = v + 1e-9;
        // The uncoordinated grid must still tile the (now tiny) speed range.
        cfg.uncoordinated.speed_step = cfg.target.v_max - cfg.target.v_min;
        cfg.evaluation.transient_z0[8] = v;
        cfg.validate().unwrap();
        let lib = RollLibrary::synthesize(&cfg).unwrap();
        let k = TransitionKernel::new(&cfg, &lib);
        (cfg, k)
    }

    #[test]
    fn field_has_speed_v0_and_circulates_on_the_circle() {
        for (x, y) in [(100.0, 0.0), (0.0, 50.0), (-30.0, -200.0), (164.0, 0.0)] {
            let (gx, gy) = StandoffStrategy::field_direction(x, y, 164.0);
            assert!(((gx * gx + gy * gy).sqrt() - 1.0).abs() < 1e-12);
        }
        // On the circle at (rd, 0) the field points along +y (counter-clockwise).
        let (gx, gy) = StandoffStrategy::field_direction(164.0, 0.0, 164.0);
        assert!(gx.abs() < 1e-12 && (gy - 1.0).abs() < 1e-12);
        // Far out it points (almost) at the centre.
        let (gx, gy) = StandoffStrategy::field_direction(1e5, 0.0, 164.0);
        assert!(gx < -0.99 && gy.abs() < 0.01);
    }

    #[test]
    fn default_radius_is_the_spec_minimum() {
        let cfg = Config::preset("paper").unwrap();
        let s = StandoffStrategy::new(&cfg);
        let at = |v: f64| (v + 18.0).powi(2) / (9.81 * 30f64.to_radians().tan());
        for v in [4.5, 8.5, 12.5] {
            assert!((s.radius(v) - at(v)).abs() < 1e-9, "{} vs {}", s.radius(v), at(v));
        }
        assert!((max_commanded_radius(&cfg) - 1.3 * at(12.5)).abs() < 1e-9);
        let mut cfg = cfg;
        cfg.standoff.radius = Some(90.0);
        assert_eq!(StandoffStrategy::new(&cfg).radius(12.0), 90.0);
        // The config-level bound is the strategy's own widest command.
        assert_eq!(
            max_commanded_radius(&cfg),
            90.0 * (1.0 + cfg.standoff.max_radius_change)
        );
    }

    #[test]
    fn target_compensation_gives_the_airspeed() {
        let cfg = Config::preset("paper").unwrap();
        let st = StandoffStrategy::new(&cfg);
        // The commanded course, flown at airspeed s, minus the target's
        // velocity must be along the field.
        for (x, y, v) in [(50.0, 20.0, 12.0), (-100.0, 80.0, 4.5), (200.0, -10.0, 8.5)] {
            let psi = st.desired_course(x, y, 120.0, v);
            let rel = (st.airspeed * psi.cos() - v, st.airspeed * psi.sin());
            let (gx, gy) = StandoffStrategy::field_direction(x, y, 120.0);
            let cross = rel.0 * gy - rel.1 * gx;
            let dot = rel.0 * gx + rel.1 * gy;
            assert!(cross.abs() < 1e-9 && dot > 0.0, "({x}, {y}, {v})");
        }
    }

    #[test]
    fn phase_error_targets_the_nearer_quadrature() {
        let at = |deg1: f64, deg2: f64| {
            let u = |d: f64| UavRel {
                x: 100.0 * d.to_radians().cos(),
                y: 100.0 * d.to_radians().sin(),
                psi: 0.0,
                roll: 2,
            };
            let cfg = Config::preset("quick").unwrap();
            StandoffStrategy::new(&cfg).phase_error(&State {
                uav: [u(deg1), u(deg2)],
                v: 1e-9,
            })
        };
        // A (numerically) stationary target: the phase is the bearing.
        assert!(at(90.0, 0.0).abs() < 1e-8);
        assert!(at(0.0, 90.0).abs() < 1e-8);
        assert!((at(120.0, 0.0) - 30f64.to_radians()).abs() < 1e-8);
        assert!((at(0.0, 60.0) - 30f64.to_radians()).abs() < 1e-8);
        assert!(at(0.0, 60.0) > 0.0 && at(60.0, 0.0) < 0.0);
        // UAV 1 ahead by 120 deg: it must widen; UAV 2 keeps rho_s.
        let cfg = Config::preset("quick").unwrap();
        let st = StandoffStrategy::new(&cfg);
        let u = |d: f64| UavRel {
            x: 150.0 * d.to_radians().cos(),
            y: 150.0 * d.to_radians().sin(),
            psi: 0.0,
            roll: 2,
        };
        let g = st.guidance(&State {
            uav: [u(120.0), u(0.0)],
            v: 1e-9,
        });
        let rho_s = st.radius(1e-9);
        assert!(g.radius[0] > rho_s && g.radius[1] == rho_s, "{g:?}");
        assert!(g.radius[0] <= rho_s * (1.0 + st.max_radius_change) + 1e-9);
    }

    #[test]
    fn orbital_phase_is_time_on_the_circle() {
        let cfg = Config::preset("paper").unwrap();
        let st = StandoffStrategy::new(&cfg);
        // Stationary target: the phase is the bearing.
        for t in [0.0, 0.5, 2.0, 4.0, 6.0] {
            assert!((st.orbital_phase(t, 1e-9) - t).abs() < 1e-9, "{t}");
        }
        // Moving target: compare with the flight time integrated directly.
        let (v, s, n) = (12.0, st.airspeed, 200_000);
        let rate = |t: f64| {
            let v0 = v * t.sin() + (s * s - v * v * t.cos().powi(2)).sqrt();
            1.0 / v0
        };
        let time = |to: f64| {
            (0..n)
                .map(|k| rate((k as f64 + 0.5) * to / n as f64) * to / n as f64)
                .sum::<f64>()
        };
        let full = time(TAU);
        for t in [0.7, 1.5, 3.0, 5.0] {
            let want = TAU * time(t) / full;
            assert!(
                (st.orbital_phase(t, v) - want).abs() < 1e-4,
                "{t}: {} vs {want}",
                st.orbital_phase(t, v)
            );
        }
        // On the left half (theta in (0, pi)) the UAV flies against the
        // target's motion: fast, so less than half the orbit's time.
        assert!(st.orbital_phase(PI, v) < 0.6 * PI);
    }

    #[test]
    fn chosen_setpoint_is_allowed_and_nearest() {
        let cfg = Config::preset("quick").unwrap();
        let st = StandoffStrategy::new(&cfg);
        let mut rng = Stream::new(11, Purpose::Test, &[]);
        for _ in 0..2000 {
            let s = crate::strategy::closed_loop::initial_condition(&cfg, &st.rolls, &mut rng);
            let mut s = s;
            s.uav[0].roll = rng.below(5) as u8;
            s.uav[1].roll = rng.below(5) as u8;
            let g = st.guidance(&s);
            for j in 0..2 {
                let (r, u) = (s.uav[j].roll, g.action.0[j]);
                assert!(st.rolls.is_allowed(r, u));
                for w in st.rolls.allowed(r) {
                    assert!(
                        (st.rolls.rad(u) - g.bank[j]).abs() <= (st.rolls.rad(w) - g.bank[j]).abs() + 1e-12
                    );
                }
            }
        }
    }

    /// Runs the standoff law on the noiseless kernel at target speed `v`
    /// for `steps` steps from the SPEC 8 transient start and returns, over
    /// the last `tail` steps, `rho_j - rd_j` and the separation angle.
    fn settle(v: f64, steps: usize, tail: usize) -> (StandoffStrategy, Vec<[f64; 2]>, Vec<f64>) {
        let (cfg, k) = noiseless(v);
        let st = StandoffStrategy::new(&cfg);
        let zero = st.rolls.zero();
        let start = State {
            uav: [
                UavRel {
                    x: -60.0,
                    y: 0.0,
                    psi: -FRAC_PI_2,
                    roll: zero,
                },
                UavRel {
                    x: 0.0,
                    y: -60.0,
                    psi: 0.0,
                    roll: zero,
                },
            ],
            v,
        };
        let mut rng = Stream::new(1, Purpose::Test, &[]);
        let mut err = Vec::new();
        let mut gamma = Vec::new();
        run_closed_loop(&k, &st, &mut rng, 0, start, steps, None, &mut |view| {
            if view.step + tail >= steps {
                let g = st.guidance(view.state);
                err.push([
                    view.state.uav[0].range() - g.radius[0],
                    view.state.uav[1].range() - g.radius[1],
                ]);
                gamma.push(view.state.separation());
            }
        });
        (st, err, gamma)
    }

    #[test]
    fn settles_on_the_circle_at_quadrature() {
        // Constant-velocity target, no noise; 20 minutes, judged on the
        // last 5. The 15 deg roll steps held for 2 s leave a limit cycle of
        // a few metres about the circle, and at constant airspeed the
        // bearing separation swings about its mean around a moving target
        // (module documentation): the test bounds the radius error and the
        // mean separation.
        for v in [4.5, 8.5, 12.0] {
            let (st, err, gamma) = settle(v, 600, 150);
            let rho_s = st.radius(v);
            let e: Vec<f64> = err.iter().flat_map(|e| e.iter().copied()).collect();
            let rms = (e.iter().map(|x| x * x).sum::<f64>() / e.len() as f64).sqrt();
            let worst = e.iter().fold(0.0f64, |m, x| m.max(x.abs()));
            let mean_gamma = (gamma.iter().sum::<f64>() / gamma.len() as f64).to_degrees();
            eprintln!(
                "v = {v}: rho_s {rho_s:.1} m, |rho - rd| rms {rms:.1} m, worst {worst:.1} m, mean separation {mean_gamma:.1} deg"
            );
            assert!(rms < 0.08 * rho_s, "v = {v}: rms radius error {rms} m of {rho_s}");
            assert!(worst < 0.25 * rho_s, "v = {v}: radius error {worst} m of {rho_s}");
            assert!(
                (mean_gamma - 90.0).abs() < 8.0,
                "v = {v}: mean separation {mean_gamma} deg"
            );
        }
    }
}
