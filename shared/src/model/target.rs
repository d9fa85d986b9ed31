//! The ground target (SPEC 2.2): a unicycle whose acceleration `a` and turn
//! rate `w` are drawn at the start of each period and held, integrated in
//! closed form.
//!
//! In the target's start frame the displacement over `T` is
//! `∫_0^T (v + a t) e^{i w t} dt = v T f1(wT) + a T^2 f2(wT)` with
//! `f1(θ) = ∫_0^1 e^{iθs} ds` and `f2(θ) = ∫_0^1 s e^{iθs} ds`. For small
//! `|θ|` both are evaluated by their power series (no cancellation as
//! `w -> 0`), otherwise by their closed forms.

use crate::model::config::Config;
use crate::num::rng::Stream;

/// Target state in a planar frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TargetState {
    pub x: f64,
    pub y: f64,
    /// Heading, rad.
    pub psi: f64,
    /// Speed, m/s.
    pub v: f64,
}

/// The sampled controls of one period.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TargetControl {
    pub a: f64,
    pub w: f64,
}

/// Outcome of one period in the target's start frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TargetStep {
    pub dx: f64,
    pub dy: f64,
    pub dpsi: f64,
    /// `sin dpsi` and `cos dpsi`, free from `f1`: `sin θ = θ Re f1`,
    /// `cos θ = 1 - θ Im f1`.
    pub sin: f64,
    pub cos: f64,
    pub v: f64,
}

#[derive(Debug, Clone)]
pub struct TargetModel {
    pub ts: f64,
    pub accel_max: f64,
    pub v_min: f64,
    pub v_max: f64,
    pub turn_radius_min: f64,
    pub turn_rate_max: f64,
    inv_ts: f64,
    inv_turn_radius: f64,
}

/// Below this `|θ|` the series are used; with 14 terms their truncation
/// error is below 0.5^14/14! ≈ 7e-16.
const SERIES_MAX: f64 = 0.5;

/// `(Re f1, Im f1, Re f2, Im f2)` at `θ`.
#[inline(always)]
pub fn f1f2(theta: f64) -> (f64, f64, f64, f64) {
    if theta.abs() < SERIES_MAX {
        f1f2_series(theta)
    } else {
        let (s, c) = crate::num::trig::sin_cos(theta);
        let t2 = theta * theta;
        (
            s / theta,
            (1.0 - c) / theta,
            (theta * s + c - 1.0) / t2,
            (s - theta * c) / t2,
        )
    }
}

/// The power series of `f1f2`, accurate to 1 ulp for `|θ| < 0.5`.
#[inline(always)]
fn f1f2_series(theta: f64) -> (f64, f64, f64, f64) {
    {
        // f1 = Σ (iθ)^n/(n+1)!,  f2 = Σ (iθ)^n/(n! (n+2)).
        // Horner in θ^2 with precomputed coefficients.
        const A: [f64; 7] = [
            1.0,
            -1.0 / 6.0,
            1.0 / 120.0,
            -1.0 / 5040.0,
            1.0 / 362_880.0,
            -1.0 / 39_916_800.0,
            1.0 / 6_227_020_800.0,
        ]; // Re f1: (-1)^k / (2k+1)!
        const B: [f64; 7] = [
            1.0 / 2.0,
            -1.0 / 24.0,
            1.0 / 720.0,
            -1.0 / 40_320.0,
            1.0 / 3_628_800.0,
            -1.0 / 479_001_600.0,
            1.0 / 87_178_291_200.0,
        ]; // Im f1 / θ: (-1)^k / (2k+2)!
        const C: [f64; 7] = [
            1.0 / 2.0,
            -1.0 / 8.0,
            1.0 / 144.0,
            -1.0 / 5760.0,
            1.0 / 403_200.0,
            -1.0 / 43_545_600.0,
            1.0 / 6_706_022_400.0,
        ]; // Re f2: (-1)^k / ((2k)! (2k+2))
        const D: [f64; 7] = [
            1.0 / 3.0,
            -1.0 / 30.0,
            1.0 / 840.0,
            -1.0 / 45_360.0,
            1.0 / 3_991_680.0,
            -1.0 / 518_918_400.0,
            1.0 / 93_405_312_000.0,
        ]; // Im f2 / θ: (-1)^k / ((2k+1)! (2k+3))
        let t2 = theta * theta;
        let h = |c: &[f64; 7]| {
            let mut acc = c[6];
            for k in (0..6).rev() {
                acc = acc * t2 + c[k];
            }
            acc
        };
        (h(&A), theta * h(&B), h(&C), theta * h(&D))
    }
}

impl TargetModel {
    pub fn new(cfg: &Config) -> Self {
        let t = &cfg.target;
        TargetModel {
            ts: cfg.timing.ts,
            accel_max: t.accel_max,
            v_min: t.v_min,
            v_max: t.v_max,
            turn_radius_min: t.turn_radius_min,
            turn_rate_max: t.turn_rate_max,
            inv_ts: 1.0 / cfg.timing.ts,
            inv_turn_radius: 1.0 / t.turn_radius_min,
        }
    }

    /// Bounds of the acceleration triangle at speed `v`.
    #[inline(always)]
    pub fn accel_bounds(&self, v: f64) -> (f64, f64) {
        (
            ((self.v_min - v) * self.inv_ts).max(-self.accel_max),
            ((self.v_max - v) * self.inv_ts).min(self.accel_max),
        )
    }

    /// `wbar = min(v/rho, (v + a Ts)/rho, w_a)`.
    #[inline(always)]
    pub fn turn_bound(&self, v: f64, a: f64) -> f64 {
        (v * self.inv_turn_radius)
            .min((v + a * self.ts) * self.inv_turn_radius)
            .min(self.turn_rate_max)
    }

    /// Draws `a`, then `w`, from one stream (this order is part of the
    /// reproducibility contract).
    #[inline(always)]
    pub fn sample_control(&self, v: f64, rng: &mut Stream) -> TargetControl {
        let (lo, hi) = self.accel_bounds(v);
        let a = rng.triangle(lo, hi);
        let wb = self.turn_bound(v, a);
        let w = rng.triangle(-wb, wb);
        TargetControl { a, w }
    }

    /// The closed-form period under held controls, in the start frame.
    #[inline(always)]
    pub fn advance(&self, v: f64, c: TargetControl) -> TargetStep {
        let theta = c.w * self.ts;
        self.finish(v, c, theta, f1f2(theta))
    }

    /// Whether the series form of [`Self::advance`] applies to turn rate `w`.
    #[inline(always)]
    pub fn series_ok(&self, w: f64) -> bool {
        (w * self.ts).abs() < SERIES_MAX
    }

    /// [`Self::advance`] for `series_ok(w)`: the same arithmetic without the
    /// branch, so batch loops vectorise. Same bits as `advance` there.
    #[inline(always)]
    pub fn advance_series(&self, v: f64, c: TargetControl) -> TargetStep {
        let t = self.ts;
        let theta = c.w * t;
        let (r1, i1, r2, i2) = f1f2_series(theta);
        self.finish(v, c, theta, (r1, i1, r2, i2))
    }

    #[inline(always)]
    fn finish(&self, v: f64, c: TargetControl, theta: f64, f: (f64, f64, f64, f64)) -> TargetStep {
        let t = self.ts;
        let (r1, i1, r2, i2) = f;
        let vt = v * t;
        let at2 = c.a * t * t;
        TargetStep {
            dx: vt * r1 + at2 * r2,
            dy: vt * i1 + at2 * i2,
            dpsi: theta,
            sin: theta * r1,
            cos: 1.0 - theta * i1,
            // Mathematically within [v_min, v_max] already; the clamp only
            // removes a last-ulp rounding excursion.
            v: (v + c.a * t).clamp(self.v_min, self.v_max),
        }
    }

    /// One random step of a target state in its own frame.
    pub fn step(&self, s: TargetState, rng: &mut Stream) -> TargetState {
        let c = self.sample_control(s.v, rng);
        let d = self.advance(s.v, c);
        let (sn, cs) = crate::num::trig::sin_cos(s.psi);
        debug_assert!((d.sin - crate::num::trig::sin(d.dpsi)).abs() < 1e-15);
        TargetState {
            x: s.x + cs * d.dx - sn * d.dy,
            y: s.y + sn * d.dx + cs * d.dy,
            psi: crate::num::trig::wrap_angle(s.psi + d.dpsi),
            v: d.v,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::num::rng::Purpose;

    fn model() -> TargetModel {
        TargetModel::new(&Config::preset("paper").unwrap())
    }

    #[test]
    fn speed_and_turn_rate_bounds_hold_per_sample() {
        let m = model();
        let mut rng = Stream::new(2, Purpose::Test, &[]);
        let mut s = TargetState {
            x: 0.0,
            y: 0.0,
            psi: 0.0,
            v: 8.5,
        };
        for i in 0..200_000 {
            // Also start from the extremes now and then.
            if i % 1000 == 0 {
                s.v = if i % 2000 == 0 { m.v_min } else { m.v_max };
            }
            let c = m.sample_control(s.v, &mut rng);
            let bound = (s.v / m.turn_radius_min)
                .min((s.v + m.accel_max * m.ts) / m.turn_radius_min)
                .min(m.turn_rate_max);
            assert!(c.w.abs() <= bound + 1e-15, "w {} bound {}", c.w, bound);
            assert!(c.w.abs() <= m.turn_bound(s.v, c.a) + 1e-15);
            assert!(c.a.abs() <= m.accel_max);
            let d = m.advance(s.v, c);
            let raw = s.v + c.a * m.ts;
            assert!(raw >= m.v_min - 1e-12 && raw <= m.v_max + 1e-12, "speed {raw}");
            s.v = d.v;
            assert!((m.v_min..=m.v_max).contains(&s.v));
        }
    }

    /// RK4 of the unicycle with held (a, w), from the origin heading 0.
    fn reference(v: f64, c: TargetControl, t: f64, n: usize) -> (f64, f64) {
        let h = t / n as f64;
        let f = |tt: f64| {
            let (sn, cs) = (c.w * tt).sin_cos();
            let vv = v + c.a * tt;
            (vv * cs, vv * sn)
        };
        let (mut x, mut y) = (0.0, 0.0);
        for i in 0..n {
            let t0 = i as f64 * h;
            let (k1, k2, k4) = (f(t0), f(t0 + h / 2.0), f(t0 + h));
            x += h / 6.0 * (k1.0 + 4.0 * k2.0 + k4.0);
            y += h / 6.0 * (k1.1 + 4.0 * k2.1 + k4.1);
        }
        (x, y)
    }

    #[test]
    fn closed_form_matches_numerical_integration() {
        let m = model();
        for &(v, a, w) in &[
            (8.5, 0.3, 0.15),
            (4.5, 0.5, 0.0),
            (12.5, -0.5, -0.2),
            (7.0, 0.1, 1e-9),
            (7.0, 0.1, -3e-5),
            (6.0, -0.2, 0.249),
            (6.0, -0.2, 0.251), // either side of the series switch
            (10.0, 0.0, 1.3),
        ] {
            let c = TargetControl { a, w };
            let d = m.advance(v, c);
            let (x, y) = reference(v, c, m.ts, 20_000);
            assert!(
                (d.dx - x).abs() < 1e-9 && (d.dy - y).abs() < 1e-9,
                "v {v} a {a} w {w}: {d:?} vs {x} {y}"
            );
            assert_eq!(d.dpsi, w * m.ts);
        }
    }

    #[test]
    fn series_and_closed_form_agree_at_the_switch() {
        for th in [0.4999999, 0.5, -0.5, 0.3, 1e-3] {
            let s = f1f2(th);
            let (sn, cs) = f64::sin_cos(th);
            let t2 = th * th;
            let c = (
                sn / th,
                (1.0 - cs) / th,
                (th * sn + cs - 1.0) / t2,
                (sn - th * cs) / t2,
            );
            // The closed forms lose ~eps/θ^2 to cancellation; 1e-12 is far
            // above that at these θ and far below any physical effect.
            assert!((s.0 - c.0).abs() < 1e-12 && (s.1 - c.1).abs() < 1e-12);
            assert!(
                (s.2 - c.2).abs() < 1e-10 && (s.3 - c.3).abs() < 1e-10,
                "{th}: {s:?} {c:?}"
            );
        }
        assert_eq!(f1f2(0.0), (1.0, 0.0, 0.5, 0.0));
    }

    #[test]
    fn triangle_draw_moments() {
        // At v = 8.5 the acceleration triangle is [-0.5, 0.5]: mean 0, variance
        // 1/24. Given a, w is a triangle on [-wbar, wbar]: E[w] = 0 and
        // E[w^2 | a] = wbar(a)^2 / 6. Tolerances: 5 Monte Carlo standard
        // errors, computed from the same draws.
        let m = model();
        let n = 200_000;
        let mut rng = Stream::new(8, Purpose::Test, &[]);
        let mut a_s = Vec::with_capacity(n);
        let mut w_s = Vec::with_capacity(n);
        let mut wbar2 = Vec::with_capacity(n);
        for _ in 0..n {
            let c = m.sample_control(8.5, &mut rng);
            a_s.push(c.a);
            w_s.push(c.w);
            wbar2.push(m.turn_bound(8.5, c.a).powi(2) / 6.0);
        }
        let mean = |x: &[f64]| x.iter().sum::<f64>() / x.len() as f64;
        let sd = |x: &[f64]| {
            let m = mean(x);
            (x.iter().map(|v| (v - m).powi(2)).sum::<f64>() / (x.len() - 1) as f64).sqrt()
        };
        let nf = n as f64;
        assert!(mean(&a_s).abs() < 5.0 * sd(&a_s) / nf.sqrt());
        let a2: Vec<f64> = a_s.iter().map(|a| a * a).collect();
        assert!((mean(&a2) - 1.0 / 24.0).abs() < 5.0 * sd(&a2) / nf.sqrt());
        assert!(mean(&w_s).abs() < 5.0 * sd(&w_s) / nf.sqrt());
        let diff: Vec<f64> = w_s.iter().zip(&wbar2).map(|(w, e)| w * w - e).collect();
        assert!(mean(&diff).abs() < 5.0 * sd(&diff) / nf.sqrt());
        // At the speed bound the acceleration cannot push further out.
        let (lo, hi) = m.accel_bounds(m.v_max);
        assert_eq!(hi, 0.0);
        assert_eq!(lo, -0.5);
        let (lo, hi) = m.accel_bounds(m.v_min + 0.2);
        assert!((lo + 0.1).abs() < 1e-12 && hi == 0.5);
    }
}
